// Stage 1: bounds of triangle centroids (a min/max reduction).
// `partial`: each workgroup reduces a grid-strided share of the chunk into
// partials[g]. `finish`: one workgroup folds the partials into result[0],
// which carries over from chunk to chunk.
#include "common.wgsl"
#include "centroid.wgsl"
#include "layout.wgsl"

// builder::bounds::Params.
struct Params {
    count: u32,
    groups: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> tris: array<f32>;
@group(0) @binding(2) var<storage, read_write> partials: array<GpuBox>;
@group(0) @binding(3) var<storage, read_write> result: array<GpuBox>;

var<workgroup> smin: array<vec3<f32>, 256>;
var<workgroup> smax: array<vec3<f32>, 256>;

fn reduce_shared(lid: u32) {
    workgroupBarrier();
    for (var s = 128u; s > 0u; s = s >> 1u) {
        if lid < s {
            smin[lid] = min(smin[lid], smin[lid + s]);
            smax[lid] = max(smax[lid], smax[lid + s]);
        }
        workgroupBarrier();
    }
}

@compute @workgroup_size(256)
fn partial(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = flat_group(wid, nwg);
    var lo = vec3<f32>(F32_MAX);
    var hi = vec3<f32>(-F32_MAX);
    for (var i = g * 256u + lid; i < params.count; i = i + params.groups * 256u) {
        let c = centroid(i);
        lo = min(lo, c);
        hi = max(hi, c);
    }
    smin[lid] = lo;
    smax[lid] = hi;
    reduce_shared(lid);
    if lid == 0u {
        partials[g] = GpuBox(vec4<f32>(smin[0], 0.0), vec4<f32>(smax[0], 0.0));
    }
}

@compute @workgroup_size(256)
fn finish(@builtin(local_invocation_index) lid: u32) {
    var lo = result[0].min.xyz;
    var hi = result[0].max.xyz;
    for (var g = lid; g < params.groups; g = g + 256u) {
        lo = min(lo, partials[g].min.xyz);
        hi = max(hi, partials[g].max.xyz);
    }
    smin[lid] = lo;
    smax[lid] = hi;
    reduce_shared(lid);
    if lid == 0u {
        result[0] = GpuBox(vec4<f32>(smin[0], 0.0), vec4<f32>(smax[0], 0.0));
    }
}
