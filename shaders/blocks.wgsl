// Stage 4: blocking over the sorted Morton codes.
// `split_levels`: for each adjacent pair (i, i+1) the length of their common
// 63-bit prefix, i.e. the level below which they fall in one block; plus a
// histogram of those levels (64 counters). `flag` marks the pairs split at
// the chosen level (prefix < level); after an exclusive scan of the flags
// (scan.wgsl), `compact` writes each boundary as (start of the next block,
// its prefix length), in order.
#include "common.wgsl"

// builder::blocks::Params.
struct Params {
    n: u32,        // pairs in this chunk (keys in the chunk minus one)
    level: u32,
    base: u32,     // global index of the chunk's first key
    _pad: u32,
}

// builder::blocks::Boundary: block `start` begins there; the keys either
// side share `prefix` bits.
struct Boundary {
    start: u32,
    prefix: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> keys: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read_write> split: array<u32>;
@group(0) @binding(3) var<storage, read_write> level_hist: array<atomic<u32>>;
@group(0) @binding(4) var<storage, read_write> offsets: array<u32>;
@group(0) @binding(5) var<storage, read_write> boundaries: array<Boundary>;

var<workgroup> local_hist: array<atomic<u32>, 64>;

// Common prefix length of two 63-bit codes (63 when equal).
fn prefix63(a: vec2<u32>, b: vec2<u32>) -> u32 {
    let x = a ^ b;
    if x.y != 0u {
        return countLeadingZeros(x.y) - 1u;
    }
    if x.x != 0u {
        return 31u + countLeadingZeros(x.x);
    }
    return 63u;
}

@compute @workgroup_size(256)
fn split_levels(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    if lid < 64u {
        atomicStore(&local_hist[lid], 0u);
    }
    workgroupBarrier();
    let i = flat_group(wid, nwg) * 256u + lid;
    if i < params.n {
        let d = prefix63(keys[i], keys[i + 1u]);
        split[i] = d;
        atomicAdd(&local_hist[d], 1u);
    }
    workgroupBarrier();
    if lid < 64u {
        let c = atomicLoad(&local_hist[lid]);
        if c != 0u {
            atomicAdd(&level_hist[lid], c);
        }
    }
}

@compute @workgroup_size(256)
fn flag(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i < params.n {
        offsets[i] = select(0u, 1u, split[i] < params.level);
    }
}

@compute @workgroup_size(256)
fn compact(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i < params.n && split[i] < params.level {
        boundaries[offsets[i]] = Boundary(params.base + i + 1u, split[i]);
    }
}
