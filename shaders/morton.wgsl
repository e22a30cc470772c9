// Stage 2: 63-bit Morton codes of triangle centroids, quantised to 21 bits
// an axis in the scene's centroid bounds, with bit 63 set for a large
// triangle (its clamped, quantised box spans a quarter of the grid on some
// axis); written as (key, triangle id) pairs for the sort. The arithmetic
// matches `builder::morton` exactly.
#include "common.wgsl"
#include "centroid.wgsl"
#include "morton_code.wgsl"

// builder::morton::Params.
struct Params {
    count: u32,
    dst_offset: u32,
    // 1.0, or 0.5 when the scene's extent overflows f32 (see builder::morton).
    pre: f32,
    _pad: u32,
    lo: vec4<f32>,     // bounds minimum, already multiplied by `pre`
    scale: vec4<f32>,  // 2^21 / extent (after `pre`), 0 on a flat axis
    hi: vec4<f32>,     // bounds maximum, already multiplied by `pre`
}

// builder::morton::LARGE_CELLS: a quarter of the 2^21 cells an axis.
const LARGE_CELLS: u32 = 524288u;

// The grid cell of a box corner clamped to the bounds and flushed as
// `centroid` flushes (builder::morton::Quantizer::is_large).
fn corner_cell(v: vec3<f32>) -> vec3<u32> {
    let m = clamp(v * params.pre, params.lo.xyz, params.hi.xyz);
    let f = select(m, vec3<f32>(0.0), abs(m) < vec3<f32>(F32_MIN_NORMAL));
    let d = (f - params.lo.xyz) * params.scale.xyz;
    return vec3<u32>(clamp(d, vec3<f32>(0.0), vec3<f32>(2097151.0)));
}

fn is_large(t: u32) -> bool {
    let a = vertex(t, 0u);
    let b = vertex(t, 1u);
    let c = vertex(t, 2u);
    let e = corner_cell(max(max(a, b), c)) - corner_cell(min(min(a, b), c));
    return any(e >= vec3<u32>(LARGE_CELLS));
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tris: array<f32>;
@group(0) @binding(2) var<storage, read> ids: array<u32>;
@group(0) @binding(3) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read_write> vals: array<u32>;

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
    let code = interleave(quantise(centroid(i)));
    keys[params.dst_offset + i] = vec2<u32>(code.x, code.y | select(0u, 0x80000000u, is_large(i)));
    vals[params.dst_offset + i] = ids[i];
}
