// Stage 2: 63-bit Morton codes of triangle centroids, quantised to 21 bits
// an axis in the scene's centroid bounds; written as (code, triangle id)
// pairs for the sort. The arithmetic matches `build::morton` exactly.
#include "common.wgsl"
#include "centroid.wgsl"

struct Params {
    count: u32,
    dst_offset: u32,
    // 1.0, or 0.5 when the scene's extent overflows f32 (see build::morton).
    pre: f32,
    _pad: u32,
    lo: vec4<f32>,     // bounds minimum, already multiplied by `pre`
    scale: vec4<f32>,  // 2^21 / extent (after `pre`), 0 on a flat axis
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tris: array<f32>;
@group(0) @binding(2) var<storage, read> ids: array<u32>;
@group(0) @binding(3) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read_write> vals: array<u32>;

fn quantise(c: vec3<f32>) -> vec3<u32> {
    let d = (c * params.pre - params.lo.xyz) * params.scale.xyz;
    return vec3<u32>(clamp(d, vec3<f32>(0.0), vec3<f32>(2097151.0)));
}

// Bit b of axis x goes to code bit 3b+2, y to 3b+1, z to 3b.
fn interleave(q: vec3<u32>) -> vec2<u32> {
    var lo = 0u;
    var hi = 0u;
    for (var b = 0u; b < 21u; b = b + 1u) {
        let bits = ((q.x >> b) & 1u) << 2u | ((q.y >> b) & 1u) << 1u | ((q.z >> b) & 1u);
        let p = 3u * b;
        if p + 2u < 32u {
            lo = lo | (bits << p);
        } else if p >= 32u {
            hi = hi | (bits << (p - 32u));
        } else {
            // b = 10: bits 30, 31 in lo, bit 32 in hi.
            lo = lo | ((bits & 3u) << p);
            hi = hi | (bits >> 2u);
        }
    }
    return vec2<u32>(lo, hi);
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i >= params.count {
        return;
    }
    keys[params.dst_offset + i] = interleave(quantise(centroid(i)));
    vals[params.dst_offset + i] = ids[i];
}
