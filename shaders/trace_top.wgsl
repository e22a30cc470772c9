// Tracer phase 1 (paper §3, pre-intersection): every ray against the
// top-level tree. `count`: records per ray. After an exclusive scan of the
// counts, `write`: the records (ray, block, t_entry) as sort keys
// (block, ray) with the bits of t_entry as the value (clustering,
// sort.wgsl), and per block (`top_counts.blocks[b]`) its records and its
// nearest entry (bits of t_entry with -0 as +0: the beams go nearest
// first); `top_counts` also counts invalid rays and holds the most records
// of one ray. The same traversal order as trace::top::cpu_pass.
#include "common.wgsl"
#include "trace_common.wgsl"

// trace::top::TopParams.
struct Params {
    n_rays: u32,
    n_top: u32,
    n_blocks: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// trace::TopThread: the top tree in depth-first order with escape indices.
struct TopThread {
    min: vec3<f32>,
    escape: u32,
    max: vec3<f32>,
    block: u32,
}

@group(0) @binding(1) var<storage, read> top: array<TopThread>;
@group(0) @binding(2) var<storage, read> rays: array<Ray>;
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> vals: array<u32>;
// trace::top::BlockTally: one block's counters, in TopCounts.
struct BlockTally {
    records: atomic<u32>,
    near: atomic<u32>,
}

// trace::top::TopCounts.
struct TopCounts {
    invalid: atomic<u32>,
    most: atomic<u32>,
    blocks: array<BlockTally>,
}

@group(0) @binding(6) var<storage, read_write> top_counts: TopCounts;

// Visits the top tree for ray i; with `emit`, writes its records from `at`.
fn visit(i: u32, emit: bool, at: u32) -> u32 {
    let r = rays[i];
    if !ray_valid(r) {
        if !emit {
            atomicAdd(&top_counts.invalid, 1u);
        }
        return 0u;
    }
    if params.n_top == 0u {
        return 0u;
    }
    // Stackless: into a hit inner node's subtree, past a missed one.
    let inv = 1.0 / ray_dir(r);
    let fin = finite3(inv);
    var k = 0u;
    var n = 0u;
    while k < params.n_top {
        let node = top[k];
        let te = ray_box(r.origin, inv, fin, r.tmin, r.tmax, node.min, node.max);
        if te < 0.0 {
            k = node.escape;
            continue;
        }
        if node.block != 0xffffffffu {
            if emit {
                let j = at + n;
                keys[j] = vec2<u32>(i, node.block);
                vals[j] = bitcast<u32>(te);
                atomicAdd(&top_counts.blocks[node.block].records, 1u);
                atomicMin(&top_counts.blocks[node.block].near, select(bitcast<u32>(te), 0u, te == 0.0));
            }
            n = n + 1u;
            k = node.escape;
        } else {
            k = k + 1u;
        }
    }
    return n;
}

@compute @workgroup_size(256)
fn count(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i == 0u {
        counts[params.n_rays] = 0u;
    }
    if i < params.n_rays {
        let c = visit(i, false, 0u);
        counts[i] = c;
        // The most records of one ray: the host checks the u32 scan of
        // the counts cannot have wrapped.
        atomicMax(&top_counts.most, c);
    }
}

@compute @workgroup_size(256)
fn write(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i < params.n_rays {
        visit(i, true, counts[i]);
    }
}
