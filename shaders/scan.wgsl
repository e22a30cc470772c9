// Exclusive prefix sum of u32, in place, 1024 elements a workgroup, over
// data[offset .. offset + n].
// `reduce` writes each block's total to sums[g]; the host scans `sums`
// (recursively, with these same entries) and `scan_blocks` then scans
// each block and adds sums[g] when add_offsets is set.
#include "common.wgsl"

// gpu::scan::Params.
struct Params {
    n: u32,
    add_offsets: u32,
    offset: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> sums: array<u32>;

var<workgroup> sh: array<u32, 256>;

fn load(i: u32) -> u32 {
    if i < params.n {
        return data[params.offset + i];
    }
    return 0u;
}

fn store(i: u32, v: u32) {
    if i < params.n {
        data[params.offset + i] = v;
    }
}

@compute @workgroup_size(256)
fn reduce(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = flat_group(wid, nwg);
    let base = g * 1024u + lid * 4u;
    sh[lid] = load(base) + load(base + 1u) + load(base + 2u) + load(base + 3u);
    workgroupBarrier();
    for (var s = 128u; s > 0u; s = s >> 1u) {
        if lid < s {
            sh[lid] = sh[lid] + sh[lid + s];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        sums[g] = sh[0];
    }
}

@compute @workgroup_size(256)
fn scan_blocks(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = flat_group(wid, nwg);
    let base = g * 1024u + lid * 4u;
    let v0 = load(base);
    let v1 = load(base + 1u);
    let v2 = load(base + 2u);
    let v3 = load(base + 3u);
    let total = v0 + v1 + v2 + v3;
    // Hillis-Steele inclusive scan of the thread totals.
    sh[lid] = total;
    workgroupBarrier();
    for (var off = 1u; off < 256u; off = off << 1u) {
        var x = 0u;
        if lid >= off {
            x = sh[lid - off];
        }
        workgroupBarrier();
        sh[lid] = sh[lid] + x;
        workgroupBarrier();
    }
    var acc = sh[lid] - total;
    if params.add_offsets != 0u {
        acc = acc + sums[g];
    }
    store(base, acc);
    acc = acc + v0;
    store(base + 1u, acc);
    acc = acc + v1;
    store(base + 2u, acc);
    acc = acc + v2;
    store(base + 3u, acc);
}
