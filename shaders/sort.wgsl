// Stable LSD radix sort of (64-bit key, u32 value) pairs, 8 bits a pass.
// A tile is 2048 elements (256 threads x 8 rounds), one workgroup each.
// `histogram`: digit counts per tile into hist[digit * tiles + tile], so
// one exclusive scan of `hist` (scan.wgsl) gives every tile's output base
// per digit. `scatter`: stable ranks within a round from per-digit bit
// masks (atomicOr is order-independent, so the result is deterministic
// and needs no subgroup operations).
#include "common.wgsl"

// gpu::sort::Params.
struct Params {
    n: u32,
    shift: u32,
    tiles: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> keys_in: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> vals_in: array<u32>;
@group(0) @binding(3) var<storage, read_write> keys_out: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read_write> vals_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> hist: array<u32>;

const ROUNDS: u32 = 8u;

var<workgroup> counts: array<atomic<u32>, 256>;
var<workgroup> masks: array<atomic<u32>, 4096>;
var<workgroup> running: array<u32, 256>;

fn digit(k: vec2<u32>) -> u32 {
    let w = select(k.x, k.y, params.shift >= 32u);
    return (w >> (params.shift & 31u)) & 255u;
}

@compute @workgroup_size(256)
fn histogram(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = flat_group(wid, nwg);
    atomicStore(&counts[lid], 0u);
    workgroupBarrier();
    for (var r = 0u; r < ROUNDS; r = r + 1u) {
        let i = tile * 256u * ROUNDS + r * 256u + lid;
        if i < params.n {
            atomicAdd(&counts[digit(keys_in[i])], 1u);
        }
    }
    workgroupBarrier();
    hist[lid * params.tiles + tile] = atomicLoad(&counts[lid]);
}

@compute @workgroup_size(256)
fn scatter(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let tile = flat_group(wid, nwg);
    running[lid] = hist[lid * params.tiles + tile];
    for (var w = 0u; w < 16u; w = w + 1u) {
        atomicStore(&masks[lid * 16u + w], 0u);
    }
    workgroupBarrier();
    let word = lid >> 5u;
    let bit = 1u << (lid & 31u);
    // Two mask sets, alternating by round: clearing one set and counting it
    // into `running` shares a phase with filling the other, so a round
    // needs two barriers, not three.
    for (var r = 0u; r < ROUNDS; r = r + 1u) {
        let half = (r & 1u) * 8u;
        let i = tile * 256u * ROUNDS + r * 256u + lid;
        let valid = i < params.n;
        var d = 0u;
        var key = vec2<u32>(0u);
        if valid {
            key = keys_in[i];
            d = digit(key);
            atomicOr(&masks[d * 16u + half + word], bit);
        }
        workgroupBarrier();
        if valid {
            var rank = countOneBits(atomicLoad(&masks[d * 16u + half + word]) & (bit - 1u));
            for (var w = 0u; w < word; w = w + 1u) {
                rank = rank + countOneBits(atomicLoad(&masks[d * 16u + half + w]));
            }
            let dst = running[d] + rank;
            keys_out[dst] = key;
            vals_out[dst] = vals_in[i];
        }
        workgroupBarrier();
        var c = 0u;
        for (var w = 0u; w < 8u; w = w + 1u) {
            c = c + countOneBits(atomicLoad(&masks[lid * 16u + half + w]));
            atomicStore(&masks[lid * 16u + half + w], 0u);
        }
        running[lid] = running[lid] + c;
    }
}
