// 63-bit Morton codes, the same arithmetic as builder::morton::Quantizer.
// Needs `params` with `pre: f32`, `lo: vec4<f32>` and `scale: vec4<f32>`
// in the including shader.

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

