// Layouts and tests shared by the tracer passes; the same arithmetic as
// trace::{ray_box, ray_triangle} on the CPU.

struct Node {
    min: vec3<f32>,
    first: u32,
    max: vec3<f32>,
    count: u32,
}

struct Ray {
    origin: vec3<f32>,
    tmin: f32,
    dir: vec3<f32>,
    tmax: f32,
}

struct Hit {
    t: f32,
    tri: u32,
    u: f32,
    v: f32,
}

fn is_finite(x: f32) -> bool {
    return abs(x) <= F32_MAX;
}

fn ray_valid(r: Ray) -> bool {
    let ok = is_finite(r.origin.x) && is_finite(r.origin.y) && is_finite(r.origin.z)
        && is_finite(r.dir.x) && is_finite(r.dir.y) && is_finite(r.dir.z);
    return ok && any(r.dir != vec3<f32>(0.0)) && r.tmin >= 0.0 && r.tmin <= r.tmax;
}

// Entry distance of the ray's [tmin, tmax] into the box, or -1 on a miss.
// NaN (0 x inf on a slab edge) must not open the interval, as on the CPU
// where min/max ignore a NaN operand.
fn is_nan(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

// min and max that ignore a NaN operand, like Rust's f32::min / max.
fn min_num(a: f32, b: f32) -> f32 {
    if is_nan(a) { return b; }
    if is_nan(b) { return a; }
    return min(a, b);
}

fn max_num(a: f32, b: f32) -> f32 {
    if is_nan(a) { return b; }
    if is_nan(b) { return a; }
    return max(a, b);
}

fn ray_box_nan(o: vec3<f32>, inv: vec3<f32>, tmin: f32, tmax: f32, lo: vec3<f32>, hi: vec3<f32>) -> f32 {
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    // As glam: per-axis min/max, then the max (min) element, then the interval.
    let a0 = vec3<f32>(min_num(t0.x, t1.x), min_num(t0.y, t1.y), min_num(t0.z, t1.z));
    let a1 = vec3<f32>(max_num(t0.x, t1.x), max_num(t0.y, t1.y), max_num(t0.z, t1.z));
    let near = max_num(max_num(max_num(a0.x, a0.y), a0.z), tmin);
    let far = min_num(min_num(min_num(a1.x, a1.y), a1.z), tmax);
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
    let far = min(min(min(a1.x, a1.y), a1.z), tmax);
    return select(-1.0, near, near <= far);
}

fn finite3(v: vec3<f32>) -> bool {
    return is_finite(v.x) && is_finite(v.y) && is_finite(v.z);
}

// Watertight ray/triangle test (Woop, Benthin, Wald 2013) in f32, as
// trace::ray_triangle. Returns (t, u, v), t < 0 on a miss.
fn ray_triangle(r: Ray, v0: vec3<f32>, v1: vec3<f32>, v2: vec3<f32>) -> vec3<f32> {
    let miss = vec3<f32>(-1.0, 0.0, 0.0);
    let d = r.dir;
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
    let ax = a[kx] - sx * a[kz];
    let ay = a[ky] - sy * a[kz];
    let bx = b[kx] - sx * b[kz];
    let by = b[ky] - sy * b[kz];
    let cx = c[kx] - sx * c[kz];
    let cy = c[ky] - sy * c[kz];
    let u = cx * by - cy * bx;
    let vv = ax * cy - ay * cx;
    let w = bx * ay - by * ax;
    if (u < 0.0 || vv < 0.0 || w < 0.0) && (u > 0.0 || vv > 0.0 || w > 0.0) {
        return miss;
    }
    let det = u + vv + w;
    if det == 0.0 {
        return miss;
    }
    let t_scaled = u * (sz * a[kz]) + vv * (sz * b[kz]) + w * (sz * c[kz]);
    let inv = 1.0 / det;
    // The distance from the triangle's plane, as trace::plane_distance:
    // precise where the sheared sum cancels.
    let e1 = v1 - v0;
    let e2 = v2 - v0;
    let n = vec3<f32>(e1.y * e2.z - e2.y * e1.z, e1.z * e2.x - e2.z * e1.x, e1.x * e2.y - e2.x * e1.y);
    let tp = (a.x * n.x + a.y * n.y + a.z * n.z) / (d.x * n.x + d.y * n.y + d.z * n.z);
    let t = select(t_scaled * inv, tp, is_finite(tp));
    if !(t >= r.tmin && t <= r.tmax) {
        return miss;
    }
    return vec3<f32>(t, vv * inv, w * inv);
}
