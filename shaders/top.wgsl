// Stage 6: the top-level LBVH over block boxes (Karras 2012), the same
// arithmetic as builder::top on the CPU.
// `codes`: 63-bit Morton codes of the box centres with the block index as
// the value (sorted next by sort.wgsl). `radix`: internal node i finds its
// range and split and writes its two children at slots 2i+1 and 2i+2
// (a leaf's record in full; an internal child's link, and its slot).
// `refit`: each leaf folds its box into every ancestor with atomic min/max
// on order-preserving integer encodings. `finish`: decodes those boxes.
#include "common.wgsl"
#include "morton_code.wgsl"
#include "layout.wgsl"

// builder::top::Params.
struct Params {
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    lo: vec4<f32>,
    scale: vec4<f32>,
    pre: f32,
    _pad3: u32,
    _pad4: u32,
    _pad5: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> boxes: array<GpuBox>;
@group(0) @binding(2) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> vals: array<u32>;
@group(0) @binding(4) var<storage, read_write> nodes: array<Node>;
@group(0) @binding(5) var<storage, read_write> slot_of: array<u32>;
@group(0) @binding(6) var<storage, read_write> acc: array<atomic<u32>>;

@compute @workgroup_size(256)
fn codes(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i >= params.n {
        return;
    }
    let c = (boxes[i].min.xyz + boxes[i].max.xyz) * 0.5;
    keys[i] = interleave(quantise(c));
    vals[i] = i;
}

fn clz64(x: vec2<u32>) -> i32 {
    if x.y != 0u {
        return i32(countLeadingZeros(x.y));
    }
    return 32 + i32(countLeadingZeros(x.x));
}

// Common prefix of sorted keys i and j, extended by the block index on
// equal codes; -1 outside.
fn delta(i: i32, j: i32) -> i32 {
    if j < 0 || j >= i32(params.n) {
        return -1;
    }
    let a = keys[u32(i)];
    let b = keys[u32(j)];
    if a.x != b.x || a.y != b.y {
        return clz64(a ^ b);
    }
    return 64 + i32(countLeadingZeros(vals[u32(i)] ^ vals[u32(j)]));
}

fn leaf_node(k: u32) -> Node {
    let b = vals[k];
    return Node(boxes[b].min.xyz, b, boxes[b].max.xyz, 1u);
}

@compute @workgroup_size(256)
fn radix(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let iu = flat_group(wid, nwg) * 256u + lid;
    if iu + 1u >= params.n {
        return;
    }
    let i = i32(iu);
    var d = 1;
    if delta(i, i + 1) - delta(i, i - 1) < 0 {
        d = -1;
    }
    let dmin = delta(i, i - d);
    var lmax = 2;
    while delta(i, i + lmax * d) > dmin {
        lmax = lmax * 2;
    }
    var l = 0;
    var t = lmax / 2;
    while t >= 1 {
        if delta(i, i + (l + t) * d) > dmin {
            l = l + t;
        }
        t = t / 2;
    }
    let j = i + l * d;
    let dnode = delta(i, j);
    var s = 0;
    t = (l + 1) / 2;
    loop {
        if delta(i, i + (s + t) * d) > dnode {
            s = s + t;
        }
        if t == 1 {
            break;
        }
        t = (t + 1) / 2;
    }
    let gamma = i + s * d + min(d, 0);
    let lo = min(i, j);
    let hi = max(i, j);
    for (var k = 0; k < 2; k = k + 1) {
        let c = gamma + k;
        let slot = 2u * iu + 1u + u32(k);
        let is_leaf = (k == 0 && lo == c) || (k == 1 && hi == c);
        if is_leaf {
            nodes[slot] = leaf_node(u32(c));
        } else {
            nodes[slot] = Node(vec3<f32>(0.0), 2u * u32(c) + 1u, vec3<f32>(0.0), 0u);
            slot_of[u32(c)] = slot;
        }
    }
    if iu == 0u {
        nodes[0] = Node(vec3<f32>(0.0), 1u, vec3<f32>(0.0), 0u);
        slot_of[0] = 0u;
    }
}

@compute @workgroup_size(256)
fn refit(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = flat_group(wid, nwg) * 256u + lid;
    if s == 0u || s >= 2u * params.n - 1u || nodes[s].count == 0u {
        return;
    }
    let lo = nodes[s].min;
    let hi = nodes[s].max;
    var up = s;
    while up != 0u {
        let p = slot_of[(up - 1u) / 2u];
        for (var a = 0u; a < 3u; a = a + 1u) {
            atomicMin(&acc[8u * p + a], to_ordered(lo[a]));
            atomicMax(&acc[8u * p + 4u + a], to_ordered(hi[a]));
        }
        up = p;
    }
}

@compute @workgroup_size(256)
fn finish(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = flat_group(wid, nwg) * 256u + lid;
    if s >= 2u * params.n - 1u || nodes[s].count != 0u {
        return;
    }
    var lo = vec3<f32>(0.0);
    var hi = vec3<f32>(0.0);
    for (var a = 0u; a < 3u; a = a + 1u) {
        lo[a] = from_ordered(atomicLoad(&acc[8u * s + a]));
        hi[a] = from_ordered(atomicLoad(&acc[8u * s + 4u + a]));
    }
    nodes[s].min = lo;
    nodes[s].max = hi;
}
