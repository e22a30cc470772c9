// Tracer phase 3 (paper §3, local intersection): the records of one block
// (a beam: sorted (ray, block) keys with t_entry bits as values), each ray through the
// block's tree. Closest hit keeps the nearest t (the smaller triangle id on
// equal t); a record whose t_entry is beyond the ray's hit is skipped and
// counted; any hit stops at the first hit. A ray has at most one record a
// block, so no two threads of a beam write the same hit. `clear`: every
// hit of the batch to a miss and the counters to 0, before the beams;
// `tally`: hits of the batch into counters.hits, after them.
#include "common.wgsl"
#include "trace_common.wgsl"

// trace::block::BlockParams.
struct Params {
    start: u32,
    len: u32,
    any_hit: u32,
    _pad: u32,
}

// trace::block::BlockCounters: the batch's totals, read back by the host.
struct Counters {
    // Records whose entry lies beyond the ray's hit (any hit: after one).
    skipped: atomic<u32>,
    // Far children dropped because the stack was full (refused on the host).
    overflows: atomic<u32>,
    hits: atomic<u32>,
    _pad: atomic<u32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> rays: array<Ray>;
@group(0) @binding(2) var<storage, read> keys: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> t_entry: array<u32>;
@group(0) @binding(4) var<storage, read> nodes: array<Node>;
@group(0) @binding(5) var<storage, read> tris: array<BlockTriangle>;
@group(0) @binding(6) var<storage, read_write> hits: array<Hit>;
@group(0) @binding(7) var<storage, read_write> counters: Counters;

@compute @workgroup_size(64)
fn clear(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 64u + lid;
    if i == 0u {
        atomicStore(&counters.skipped, 0u);
        atomicStore(&counters.overflows, 0u);
        atomicStore(&counters.hits, 0u);
        atomicStore(&counters._pad, 0u);
    }
    if i < params.len {
        hits[i] = Hit(bitcast<f32>(0x7f800000u), 0xffffffffu, 0.0, 0.0);
    }
}

@compute @workgroup_size(64)
fn tally(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 64u + lid;
    if i < params.len && hits[i].tri != 0xffffffffu {
        atomicAdd(&counters.hits, 1u);
    }
}

@compute @workgroup_size(64)
fn intersect(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 64u + lid;
    if i >= params.len {
        return;
    }
    let ray = keys[params.start + i].x;
    let te = bitcast<f32>(t_entry[params.start + i]);
    let r = rays[ray];
    var h = hits[ray];
    let is_hit = h.tri != 0xffffffffu;
    if (params.any_hit == 0u && !within(te, h.t)) || (params.any_hit != 0u && is_hit) {
        atomicAdd(&counters.skipped, 1u);
        return;
    }
    // Nearer child first; the farther one waits on the stack with its
    // entry distance and is dropped if the hit has come closer by then.
    let inv = 1.0 / ray_dir(r);
    let fin = finite3(inv);
    var stack: array<vec2<u32>, 64>;
    var sp = 0u;
    var idx = 0u;
    let root = nodes[0];
    var live = ray_box(r.origin, inv, fin, r.tmin, min(h.t, r.tmax), root.min, root.max) >= 0.0;
    while live {
        let node = nodes[idx];
        if node.count == 0u {
            let tmax = min(h.t, r.tmax);
            let a = nodes[node.first];
            let b = nodes[node.first + 1u];
            let ta = ray_box(r.origin, inv, fin, r.tmin, tmax, a.min, a.max);
            let tb = ray_box(r.origin, inv, fin, r.tmin, tmax, b.min, b.max);
            if ta >= 0.0 && tb >= 0.0 {
                var near = node.first;
                var far = vec2<u32>(node.first + 1u, bitcast<u32>(tb));
                if tb < ta {
                    near = node.first + 1u;
                    far = vec2<u32>(node.first, bitcast<u32>(ta));
                }
                if sp < 64u {
                    stack[sp] = far;
                    sp = sp + 1u;
                } else {
                    atomicAdd(&counters.overflows, 1u);
                }
                idx = near;
                continue;
            }
            if ta >= 0.0 {
                idx = node.first;
                continue;
            }
            if tb >= 0.0 {
                idx = node.first + 1u;
                continue;
            }
        } else {
            var done = false;
            for (var k = node.first; k < node.first + node.count; k = k + 1u) {
                let tri = tris[k];
                let id = tri.id;
                let x = ray_triangle(r, tri.v0, tri.v1, tri.v2);
                if x.x >= 0.0 && (x.x < h.t || (x.x == h.t && id < h.tri)) {
                    h = Hit(x.x, id, x.y, x.z);
                    if params.any_hit != 0u {
                        done = true;
                        break;
                    }
                }
            }
            if done {
                break;
            }
        }
        // Next: the nearest waiting node the hit has not passed.
        live = false;
        while sp > 0u {
            sp = sp - 1u;
            if within(bitcast<f32>(stack[sp].y), min(h.t, r.tmax)) {
                idx = stack[sp].x;
                live = true;
                break;
            }
        }
    }
    hits[ray] = h;
}
