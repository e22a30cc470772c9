// Stage 2: 63-bit Morton codes of triangle centroids, quantised to 21 bits
// an axis in the scene's centroid bounds; written as (code, triangle id)
// pairs for the sort. The arithmetic matches `builder::morton` exactly.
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
    keys[params.dst_offset + i] = interleave(quantise(centroid(i)));
    vals[params.dst_offset + i] = ids[i];
}
