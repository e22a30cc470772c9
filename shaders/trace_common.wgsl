// Ray tests shared by the tracer passes (their layouts: layout.wgsl); the
// same arithmetic as trace::{ray_box, ray_triangle} on the CPU.

#include "layout.wgsl"

fn is_finite(x: f32) -> bool {
    return abs(x) <= F32_MAX;
}

// The direction as both backends trace it (trace::Ray::traced_dir):
// subnormal components read as 0, by their bits, whether or not this GPU
// flushes subnormals itself.
fn ray_dir(r: Ray) -> vec3<f32> {
    let b = bitcast<vec3<u32>>(r.dir) & vec3<u32>(0x7f800000u);
    return select(r.dir, vec3<f32>(0.0), b == vec3<u32>(0u));
}

// trace::MAX_DIR, 2^100.
const MAX_DIR: f32 = 1267650600228229401496703205376.0;

fn ray_valid(r: Ray) -> bool {
    let ok = is_finite(r.origin.x) && is_finite(r.origin.y) && is_finite(r.origin.z)
        && is_finite(r.dir.x) && is_finite(r.dir.y) && is_finite(r.dir.z);
    let d = ray_dir(r);
    let big = max(max(abs(d.x), abs(d.y)), abs(d.z));
    return ok && any(d != vec3<f32>(0.0)) && big <= MAX_DIR && r.tmin >= 0.0 && r.tmin <= r.tmax;
}

// trace::SLAB_PAD, 1 + 2^-19: the slab test's far distance is padded by it
// so that a box the exact ray touches (at an edge, a corner, a flat face)
// always passes (Ize 2013).
const SLAB_PAD: f32 = 1.0000019073486328125;

// trace::within: a node or record entered at `te` may still hold a hit
// before `limit`; the slab test's own padded comparison.
fn within(te: f32, limit: f32) -> bool {
    return te <= limit * SLAB_PAD;
}

fn is_nan(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

// A NaN slab distance is 0 x inf: the ray lies in that face's plane, which
// then does not bound it: -inf on the near side, +inf on the far one.
fn nan_to(x: f32, v: f32) -> f32 {
    return select(x, v, is_nan(x));
}

// Entry distance of the ray's [tmin, tmax] into the box, or -1 on a miss,
// as trace::ray_box: any ray, axis-parallel ones included.
fn ray_box_nan(o: vec3<f32>, inv: vec3<f32>, tmin: f32, tmax: f32, lo: vec3<f32>, hi: vec3<f32>) -> f32 {
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    let ninf = bitcast<f32>(0xff800000u);
    let pinf = bitcast<f32>(0x7f800000u);
    let n0 = min(nan_to(t0.x, ninf), nan_to(t1.x, ninf));
    let n1 = min(nan_to(t0.y, ninf), nan_to(t1.y, ninf));
    let n2 = min(nan_to(t0.z, ninf), nan_to(t1.z, ninf));
    let f0 = max(nan_to(t0.x, pinf), nan_to(t1.x, pinf));
    let f1 = max(nan_to(t0.y, pinf), nan_to(t1.y, pinf));
    let f2 = max(nan_to(t0.z, pinf), nan_to(t1.z, pinf));
    let near = max(max(max(n0, n1), n2), tmin);
    let far = min(min(min(f0, f1), f2), tmax) * SLAB_PAD;
    return select(-1.0, near, near <= far);
}

// ray_box_nan where the reciprocal direction is finite (`finite_inv`): no
// slab product can then be NaN and plain min/max give the same result
// (trace::RaySlabs on the CPU); other rays take the NaN-aware path.
fn ray_box(o: vec3<f32>, inv: vec3<f32>, finite_inv: bool, tmin: f32, tmax: f32, lo: vec3<f32>, hi: vec3<f32>) -> f32 {
    if !finite_inv {
        return ray_box_nan(o, inv, tmin, tmax, lo, hi);
    }
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    let a0 = min(t0, t1);
    let a1 = max(t0, t1);
    let near = max(max(max(a0.x, a0.y), a0.z), tmin);
    let far = min(min(min(a1.x, a1.y), a1.z), tmax) * SLAB_PAD;
    return select(-1.0, near, near <= far);
}

fn finite3(v: vec3<f32>) -> bool {
    return is_finite(v.x) && is_finite(v.y) && is_finite(v.z);
}

// 2^-e for x in [2^e, 2^(e+1)), from the bits; 1 for 0, subnormal, inf, NaN.
fn pow2_recip(x: f32) -> f32 {
    let e = (bitcast<u32>(x) >> 23u) & 0xffu;
    if e == 0u || e == 255u {
        return 1.0;
    }
    return bitcast<f32>(max(254u - e, 1u) << 23u);
}

fn is_subnormal(x: f32) -> bool {
    let b = bitcast<u32>(x) & 0x7fffffffu;
    return b != 0u && b < 0x00800000u;
}

// 0 for a subnormal x, by its bits.
fn flush(x: f32) -> f32 {
    return select(x, 0.0, is_subnormal(x));
}

// Watertight ray/triangle test (Woop, Benthin, Wald 2013) in f32, as
// trace::ray_triangle. Returns (t, u, v), t < 0 on a miss.
fn ray_triangle(r: Ray, v0: vec3<f32>, v1: vec3<f32>, v2: vec3<f32>) -> vec3<f32> {
    let miss = vec3<f32>(-1.0, 0.0, 0.0);
    let d = ray_dir(r);
    let ad = abs(d);
    var kz = 0u;
    if ad.y > ad[kz] { kz = 1u; }
    if ad.z > ad[kz] { kz = 2u; }
    var kx = (kz + 1u) % 3u;
    var ky = (kx + 1u) % 3u;
    if d[kz] < 0.0 {
        let tmp = kx;
        kx = ky;
        ky = tmp;
    }
    let sx = d[kx] / d[kz];
    let sy = d[ky] / d[kz];
    let sz = 1.0 / d[kz];
    let a = v0 - r.origin;
    let b = v1 - r.origin;
    let c = v2 - r.origin;
    let ax0 = a[kx] - sx * a[kz];
    let ay0 = a[ky] - sy * a[kz];
    let bx0 = b[kx] - sx * b[kz];
    let by0 = b[ky] - sy * b[kz];
    let cx0 = c[kx] - sx * c[kz];
    let cy0 = c[ky] - sy * c[kz];
    // Scaled by a power of two so the largest is about 1 (exact), as on the
    // CPU: no edge product underflows (or flushes) in a tiny scene or
    // overflows in a huge one.
    let k = pow2_recip(max(max(max(abs(ax0), abs(ay0)), max(abs(bx0), abs(by0))), max(abs(cx0), abs(cy0))));
    let ax = ax0 * k;
    let ay = ay0 * k;
    let bx = bx0 * k;
    let by = by0 * k;
    let cx = cx0 * k;
    let cy = cy0 * k;
    // Subnormal edge values read as 0, as on the CPU (this GPU may flush
    // them anyway); an edge-on or subnormal determinant is a miss.
    let u = flush(cx * by - cy * bx);
    let vv = flush(ax * cy - ay * cx);
    let w = flush(bx * ay - by * ax);
    if (u < 0.0 || vv < 0.0 || w < 0.0) && (u > 0.0 || vv > 0.0 || w > 0.0) {
        return miss;
    }
    let det = u + vv + w;
    if det == 0.0 || is_subnormal(det) {
        return miss;
    }
    let t_scaled = u * (sz * a[kz]) + vv * (sz * b[kz]) + w * (sz * c[kz]);
    let inv = 1.0 / det;
    // The distance from the triangle's plane, as trace::intersect::plane_distance:
    // precise where the sheared sum cancels.
    let e1 = v1 - v0;
    let e2 = v2 - v0;
    let n0 = vec3<f32>(e1.y * e2.z - e2.y * e1.z, e1.z * e2.x - e2.z * e1.x, e1.x * e2.y - e2.x * e1.y);
    // Scaled by a power of two to about unit length (exact), so a.n does
    // not overflow or underflow for huge or tiny scenes (bvh::pow2_recip).
    let n = n0 * pow2_recip(max(max(abs(n0.x), abs(n0.y)), abs(n0.z)));
    let tp = (a.x * n.x + a.y * n.y + a.z * n.z) / (d.x * n.x + d.y * n.y + d.z * n.z);
    let t = select(t_scaled * inv, tp, is_finite(tp));
    // A finite t, as on the CPU: a hit past f32's range is no hit.
    if !(t >= r.tmin && t <= r.tmax && is_finite(t)) {
        return miss;
    }
    return vec3<f32>(t, vv * inv, w * inv);
}
