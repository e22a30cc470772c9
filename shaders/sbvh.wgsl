// Stage 5: one block's SBVH, one tree level per round of these passes; the
// same algorithm as builder::sbvh on the CPU (see its module doc).
//   plan      per task: its chunk count when it is big (see CHUNK), and
//             whether `decide` takes it.
//   decide_small  one invocation per small task (see SMALL): the decision
//             of `decide` from bins in private memory, without atomics.
//   decide    one workgroup per medium task: bounds, centroid bounds, object
//             bins, the best object split, the overlap test, spatial bins
//             with triangles clipped to the planes, the best spatial split.
//             Bins are workgroup atomics (counts, and min/max of
//             order-preserving integer encodings), so the result does not
//             depend on thread order. Writes its estimated duplicates.
//   big_*     the same for big tasks, a workgroup per chunk of CHUNK refs,
//             in five passes: bounds, object bins, object split, spatial
//             bins, spatial split; chunks' bins are merged exactly.
//   choose    per task, after a scan of the duplicates: spatial if the
//             budget allows, else object; leaf or split.
//   flags     per ref: goes left, right or both (unsplitting, clipping).
//   finalize  per task, after a scan of the flags: side counts; a split
//             with an empty side halves in order instead.
//   emit      per task, after a scan of the task counts: the node, its
//             children's tasks, and the level's totals.
//   scatter   per ref: to its leaf's slot, or to its child's range.
//   advance   one invocation, after scatter: the next level's parameters
//             from this level's totals, into the control buffer, and the
//             next level's workgroup counts (see `arm`). The host copies
//             the parameters into `params` at each level's start and
//             dispatches every pass indirectly, so levels run one after
//             another with no read-back between them.
#include "common.wgsl"
#include "layout.wgsl"

// builder::sbvh::GpuParams.
struct Params {
    n_tasks: u32,
    n_refs: u32,
    ref_in: u32,
    ref_out: u32,
    task_in: u32,
    task_out: u32,
    leaf_base: u32,
    node_base: u32,
    total_refs: u32,
    max_refs: u32,
    max_leaf: u32,
    bins: u32,
    sbins: u32,
    min_overlap: f32,
    spatial_allowed: u32,
    // builder::sbvh::Area: half areas are of boxes scaled by this power of two.
    area_scale: f32,
}

// builder::sbvh::GpuRef.
struct Ref {
    min: vec3<f32>,
    tri: u32,
    max: vec3<f32>,
    task: u32,
}

// builder::sbvh::GpuTask.
struct Task {
    start: u32,
    count: u32,
    node: u32,
    _pad: u32,
}

// builder::sbvh::GpuDecision; mode: 0 leaf, 1 object, 2 spatial, 3 halve.
struct Decision {
    bmin: vec3<f32>,
    mode: u32,
    bmax: vec3<f32>,
    count: u32,
    cmin: vec3<f32>,
    o_axis: u32,
    o_scale: f32,
    o_bin: u32,
    o_cost: f32,
    o_valid: u32,
    s_lmin: vec3<f32>,
    s_axis: u32,
    s_lmax: vec3<f32>,
    s_valid: u32,
    s_rmin: vec3<f32>,
    s_nl: u32,
    s_rmax: vec3<f32>,
    s_nr: u32,
    s_plane: f32,
    s_cost: f32,
    nl: u32,
    nr: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// crate::bvh::BlockTriangle rows, read as three vec4 a triangle: vert() picks
// a vertex by a runtime index.
@group(0) @binding(1) var<storage, read> tris: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> refs: array<Ref>;
@group(0) @binding(3) var<storage, read_write> tasks: array<Task>;
@group(0) @binding(4) var<storage, read_write> decisions: array<Decision>;
@group(0) @binding(5) var<storage, read_write> flags: array<u32>;
@group(0) @binding(6) var<storage, read_write> tcount: array<u32>;

// The counts' layout, as builder::sbvh::{count_section, totals_offset}:
// after the loop's state (Ctrl), section k (0 duplicates, 1 references
// out, 2 leaf references, 3 splits) holds n_tasks + 1 words, a task's
// count and then the scanned total; the level's totals (Offsets) follow
// the four sections.
fn count_at(k: u32, t: u32) -> u32 {
    return CTRL_WORDS + k * (params.n_tasks + 1u) + t;
}

fn totals_at() -> u32 {
    return count_at(4u, 0u);
}
@group(0) @binding(7) var<storage, read_write> leaf_out: array<Ref>;
@group(0) @binding(8) var<storage, read_write> nodes: array<Node>;

// builder::sbvh::GpuCtrl: the level loop's state on the GPU, the first
// CTRL_WORDS words of `tcount` (not a binding of its own: the passes bind
// eight storage buffers, WebGPU's default limit), read and written at the
// CTRL_* word offsets. `params` is the next level's Params word by word
// (the host copies it into the uniform); `args` the workgroup counts
// (x, y, z, pad) of the indirect dispatches, by ARG_*; `scans` per scan
// (SCAN_*) and level of its recursion, gpu::scan's Params (n,
// add_offsets, offset, pad) and the level's workgroup counts;
// `scan_depth` each scan's levels, as the host recorded them for the
// buffers' capacity. `failed`: the level whose references passed the
// budget (`over` of them), 0 if none.
struct Ctrl {
    params: array<u32, 16>,
    max_wg: u32,
    level: u32,
    failed: u32,
    over: u32,
    scan_depth: vec4<u32>,
    args: array<u32, 24>,
    scans: array<u32, 128>,
}
const CTRL_MAX_WG: u32 = 16u;
const CTRL_LEVEL: u32 = 17u;
const CTRL_FAILED: u32 = 18u;
const CTRL_OVER: u32 = 19u;
const CTRL_SCAN_DEPTH: u32 = 20u;
const CTRL_ARGS: u32 = 24u;
const CTRL_SCANS: u32 = 48u;
const CTRL_WORDS: u32 = 176u;

const MAXB: u32 = 32u;
const EMPTY_MIN: u32 = 0xffffffffu;

// Workgroup state of `decide`.
var<workgroup> w_box: array<atomic<u32>, 12>;           // node box, centroid box
var<workgroup> w_cnt: array<atomic<u32>, 96>;           // object counts [axis][bin]
var<workgroup> w_obox: array<atomic<u32>, 576>;         // object boxes [axis][bin][6]
var<workgroup> w_enter: array<atomic<u32>, 96>;
var<workgroup> w_exit: array<atomic<u32>, 96>;
var<workgroup> w_sbox: array<atomic<u32>, 576>;
var<workgroup> w_cost: array<f32, 96>;
var<workgroup> w_ok: array<u32, 96>;
var<workgroup> w_spatial: u32;
var<workgroup> w_obest: u32;
var<workgroup> w_ocost: f32;

fn vert(t: u32, k: u32) -> vec3<f32> {
    return tris[3u * t + k].xyz;
}

fn half_area(lo: vec3<f32>, hi: vec3<f32>) -> f32 {
    if lo.x > hi.x || lo.y > hi.y || lo.z > hi.z {
        return 0.0;
    }
    let d = hi * params.area_scale - lo * params.area_scale;
    return d.x * d.y + d.y * d.z + d.z * d.x;
}

fn init_box(b: u32, k: u32) {
    // 6 words from b*6: min (3, start at the largest encoding), max (3, at 0).
    atomicStore(&w_obox[b * 6u + k], select(0u, EMPTY_MIN, k < 3u));
}

fn grow_obj(slot: u32, lo: vec3<f32>, hi: vec3<f32>) {
    for (var a = 0u; a < 3u; a = a + 1u) {
        atomicMin(&w_obox[slot * 6u + a], to_ordered(lo[a]));
        atomicMax(&w_obox[slot * 6u + 3u + a], to_ordered(hi[a]));
    }
}

fn grow_sp(slot: u32, lo: vec3<f32>, hi: vec3<f32>) {
    if lo.x > hi.x || lo.y > hi.y || lo.z > hi.z {
        return; // an empty part adds nothing
    }
    for (var a = 0u; a < 3u; a = a + 1u) {
        atomicMin(&w_sbox[slot * 6u + a], to_ordered(lo[a]));
        atomicMax(&w_sbox[slot * 6u + 3u + a], to_ordered(hi[a]));
    }
}

// The parts of triangle t (clipped to [lo, hi]) on either side of the
// plane p on `axis`: (lmin, lmax, rmin, rmax). Empty parts have min > max.
// builder::sbvh::CLIP_PAD, 2^-20.
const CLIP_PAD: f32 = 0.00000095367431640625;

// Edge u→w of split_box: its start on either side, its crossing on both.
// (No loop over the three edges: loops count against lavapipe's cap, see
// CHUNK.)
fn clip_edge(u: vec3<f32>, w: vec3<f32>, axis: u32, p: f32, b: ptr<function, array<vec3<f32>, 4>>) {
    let cu = u[axis];
    let cw = w[axis];
    if cu <= p {
        (*b)[0] = min((*b)[0], u);
        (*b)[1] = max((*b)[1], u);
    }
    if cu >= p {
        (*b)[2] = min((*b)[2], u);
        (*b)[3] = max((*b)[3], u);
    }
    if (cu < p && cw > p) || (cu > p && cw < p) {
        var x = u + (w - u) * ((p - cu) / (cw - cu));
        x[axis] = p;
        // Widened past its rounding error so the clipped boxes cover
        // the exact parts (builder::sbvh::split_box).
        let e = (abs(u) + abs(w)) * CLIP_PAD;
        var xl = x - e;
        var xh = x + e;
        xl[axis] = p;
        xh[axis] = p;
        (*b)[0] = min((*b)[0], xl);
        (*b)[1] = max((*b)[1], xh);
        (*b)[2] = min((*b)[2], xl);
        (*b)[3] = max((*b)[3], xh);
    }
}

fn split_box(t: u32, lo: vec3<f32>, hi: vec3<f32>, axis: u32, p: f32) -> array<vec3<f32>, 4> {
    var b = array<vec3<f32>, 4>(vec3<f32>(F32_MAX), vec3<f32>(-F32_MAX), vec3<f32>(F32_MAX), vec3<f32>(-F32_MAX));
    let v0 = vert(t, 0u);
    let v1 = vert(t, 1u);
    let v2 = vert(t, 2u);
    clip_edge(v0, v1, axis, p, &b);
    clip_edge(v1, v2, axis, p, &b);
    clip_edge(v2, v0, axis, p, &b);
    var lmin = max(b[0], lo);
    var lmax = min(b[1], hi);
    var rmin = max(b[2], lo);
    var rmax = min(b[3], hi);
    lmax[axis] = min(lmax[axis], p);
    rmin[axis] = max(rmin[axis], p);
    return array<vec3<f32>, 4>(lmin, lmax, rmin, rmax);
}

fn plane(lo: f32, ext: f32, k: u32) -> f32 {
    return lo + ext * (f32(k + 1u) / f32(params.sbins));
}

fn decode_box(which: u32, slot: u32) -> array<vec3<f32>, 2> {
    var lo = vec3<f32>(0.0);
    var hi = vec3<f32>(0.0);
    for (var a = 0u; a < 3u; a = a + 1u) {
        if which == 0u {
            lo[a] = from_ordered(atomicLoad(&w_obox[slot * 6u + a]));
            hi[a] = from_ordered(atomicLoad(&w_obox[slot * 6u + 3u + a]));
        } else {
            lo[a] = from_ordered(atomicLoad(&w_sbox[slot * 6u + a]));
            hi[a] = from_ordered(atomicLoad(&w_sbox[slot * 6u + 3u + a]));
        }
    }
    return array<vec3<f32>, 2>(lo, hi);
}

fn is_empty_bin(which: u32, slot: u32) -> bool {
    if which == 0u {
        return atomicLoad(&w_obox[slot * 6u]) == EMPTY_MIN;
    }
    return atomicLoad(&w_sbox[slot * 6u]) == EMPTY_MIN;
}

// Sweep tables of one kind of bins (0 object, 1 spatial), built by one
// thread an axis: p = bins 0..=k merged (left of the plane after bin k),
// q = bins k..end merged (right of the plane before bin k).
var<workgroup> p_lo: array<vec3<f32>, 96>;
var<workgroup> p_hi: array<vec3<f32>, 96>;
var<workgroup> p_n: array<u32, 96>;
var<workgroup> q_lo: array<vec3<f32>, 96>;
var<workgroup> q_hi: array<vec3<f32>, 96>;
var<workgroup> q_n: array<u32, 96>;

fn build_tables(which: u32, axis: u32, bins: u32) {
    var lo = vec3<f32>(F32_MAX);
    var hi = vec3<f32>(-F32_MAX);
    var n = 0u;
    for (var k = 0u; k < bins; k = k + 1u) {
        let slot = axis * MAXB + k;
        if !is_empty_bin(which, slot) {
            let b = decode_box(which, slot);
            lo = min(lo, b[0]);
            hi = max(hi, b[1]);
        }
        n = n + select(atomicLoad(&w_enter[slot]), atomicLoad(&w_cnt[slot]), which == 0u);
        p_lo[slot] = lo;
        p_hi[slot] = hi;
        p_n[slot] = n;
    }
    lo = vec3<f32>(F32_MAX);
    hi = vec3<f32>(-F32_MAX);
    n = 0u;
    for (var j = 0u; j < bins; j = j + 1u) {
        let k = bins - 1u - j;
        let slot = axis * MAXB + k;
        if !is_empty_bin(which, slot) {
            let b = decode_box(which, slot);
            lo = min(lo, b[0]);
            hi = max(hi, b[1]);
        }
        n = n + select(atomicLoad(&w_exit[slot]), atomicLoad(&w_cnt[slot]), which == 0u);
        q_lo[slot] = lo;
        q_hi[slot] = hi;
        q_n[slot] = n;
    }
}

// SAH cost of the plane after bin i on `axis` (valid when both sides
// hold references).
fn cand_cost(axis: u32, i: u32) -> f32 {
    let l = axis * MAXB + i;
    return half_area(p_lo[l], p_hi[l]) * f32(p_n[l]) + half_area(q_lo[l + 1u], q_hi[l + 1u]) * f32(q_n[l + 1u]);
}

fn cand_ok(axis: u32, i: u32) -> bool {
    let l = axis * MAXB + i;
    return p_n[l] > 0u && q_n[l + 1u] > 0u;
}

// The level-0 references: each triangle's box, task 0.
@compute @workgroup_size(256)
fn init_refs(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i >= params.n_refs {
        return;
    }
    let a = vert(i, 0u);
    let b = vert(i, 1u);
    let c = vert(i, 2u);
    refs[i] = Ref(min(min(a, b), c), i, max(max(a, b), c), 0u);
}

// Threads of a `decide` workgroup; the host compiles a narrow variant for
// levels of small tasks. The result does not depend on it.
override WG: u32 = 64u;

// Tasks of more references than this (builder::sbvh::BIG_TASK_REFS) are
// decided by the big_* passes, a workgroup per CHUNK references and their
// partial bins merged; smaller ones by `decide`, a workgroup each. Besides
// spreading a big task over the device, this bounds the loop iterations
// one invocation runs: lavapipe (llvmpipe) ends every loop of an
// invocation once all its loops together have run 65535 iterations
// (LP_MAX_TGSI_LOOP_ITERATIONS), which a workgroup binning some 40k
// references with spatial splits exceeded, silently.
const CHUNK: u32 = 1024u;
// A chunk's partial record in tcount, after the level's totals: its node
// and centroid box (12 words, as w_box) and its bins (object: 96 counts,
// 576 box words; spatial: 96 enter, 96 exit, 576 box words). The records
// fit the counts buffer at every level (builder::sbvh::BIG_TASK_REFS).
const PART_WORDS: u32 = 780u;

fn part_at(g: u32) -> u32 {
    return totals_at() + 4u + g * PART_WORDS;
}

// Empty object bins and boxes.
fn clear_object_bins(lid: u32) {
    for (var k = lid; k < 576u; k = k + WG) {
        init_box(k / 6u, k % 6u);
    }
    for (var k = lid; k < 96u; k = k + WG) {
        atomicStore(&w_cnt[k], 0u);
    }
    for (var k = lid; k < 12u; k = k + WG) {
        atomicStore(&w_box[k], select(0u, EMPTY_MIN, k % 6u < 3u));
    }
}

fn clear_spatial_bins(lid: u32) {
    for (var k = lid; k < 576u; k = k + WG) {
        atomicStore(&w_sbox[k], select(0u, EMPTY_MIN, k % 6u < 3u));
    }
    for (var k = lid; k < 96u; k = k + WG) {
        atomicStore(&w_enter[k], 0u);
        atomicStore(&w_exit[k], 0u);
    }
}

// Invocation lid's share of refs first..end: a contiguous run, so that its
// refs (in Morton order, near each other) mostly share bins and it merges
// each touched bin into the workgroup's once, not each ref.
fn run_of(first: u32, end: u32, lid: u32) -> vec2<u32> {
    let per = (end - first + WG - 1u) / WG;
    let a = min(first + lid * per, end);
    return vec2<u32>(a, min(a + per, end));
}

// Node box and centroid box of refs first..end, as ordered encodings:
// node min, node max, centroid min, centroid max.
fn bounds_private(first: u32, end: u32) -> array<vec3<u32>, 4> {
    var nlo = vec3<u32>(EMPTY_MIN);
    var nhi = vec3<u32>(0u);
    var clo = vec3<u32>(EMPTY_MIN);
    var chi = vec3<u32>(0u);
    for (var i = first; i < end; i = i + 1u) {
        let r = refs[i];
        let c = to_ordered3((r.min + r.max) * 0.5);
        nlo = min(nlo, to_ordered3(r.min));
        nhi = max(nhi, to_ordered3(r.max));
        clo = min(clo, c);
        chi = max(chi, c);
    }
    return array<vec3<u32>, 4>(nlo, nhi, clo, chi);
}

// Node box and centroid box of refs first..end into w_box.
fn bin_bounds(first: u32, end: u32, lid: u32) {
    let run = run_of(first, end, lid);
    if run.x >= run.y {
        return;
    }
    let b = bounds_private(run.x, run.y);
    for (var a = 0u; a < 3u; a = a + 1u) {
        atomicMin(&w_box[a], b[0][a]);
        atomicMax(&w_box[3u + a], b[1][a]);
        atomicMin(&w_box[6u + a], b[2][a]);
        atomicMax(&w_box[9u + a], b[3][a]);
    }
}

// w_box decoded: node min, node max, centroid min, centroid max.
fn read_box() -> array<vec3<f32>, 4> {
    var b = array<vec3<f32>, 4>(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
    for (var a = 0u; a < 3u; a = a + 1u) {
        b[0][a] = from_ordered(atomicLoad(&w_box[a]));
        b[1][a] = from_ordered(atomicLoad(&w_box[3u + a]));
        b[2][a] = from_ordered(atomicLoad(&w_box[6u + a]));
        b[3][a] = from_ordered(atomicLoad(&w_box[9u + a]));
    }
    return b;
}

fn live_axes(ext: vec3<f32>) -> vec3<bool> {
    return vec3<bool>(ext.x > 0.0, ext.y > 0.0, ext.z > 0.0);
}

fn bin_scale(ext: vec3<f32>) -> vec3<f32> {
    var scale = vec3<f32>(0.0);
    for (var a = 0u; a < 3u; a = a + 1u) {
        if ext[a] > 0.0 {
            scale[a] = f32(params.bins) / ext[a];
        }
    }
    return scale;
}

// Object bins of refs first..end on axis a, into the private bins;
// returns the touched bins.
fn objects_private(first: u32, end: u32, a: u32, cb_lo: f32, scale: f32) -> u32 {
    let bins = params.bins;
    var mask = 0u;
    for (var i = first; i < end; i = i + 1u) {
        let r = refs[i];
        let c = (r.min + r.max) * 0.5;
        let k = min(bins - 1u, u32((c[a] - cb_lo) * scale));
        let bit = 1u << k;
        if (mask & bit) == 0u {
            mask = mask | bit;
            b_lo[k] = to_ordered3(r.min);
            b_hi[k] = to_ordered3(r.max);
            b_enter[k] = 1u;
        } else {
            b_lo[k] = min(b_lo[k], to_ordered3(r.min));
            b_hi[k] = max(b_hi[k], to_ordered3(r.max));
            b_enter[k] = b_enter[k] + 1u;
        }
        b_exit[k] = b_enter[k];
    }
    return mask;
}

fn bin_objects(first: u32, end: u32, lid: u32, cb_lo: vec3<f32>, scale: vec3<f32>, live: vec3<bool>) {
    let run = run_of(first, end, lid);
    for (var a = 0u; a < 3u; a = a + 1u) {
        if !live[a] || run.x >= run.y {
            continue;
        }
        var m = objects_private(run.x, run.y, a, cb_lo[a], scale[a]);
        while m != 0u {
            let k = firstTrailingBit(m);
            m = m & (m - 1u);
            let slot = a * MAXB + k;
            atomicAdd(&w_cnt[slot], b_enter[k]);
            for (var c = 0u; c < 3u; c = c + 1u) {
                atomicMin(&w_obox[slot * 6u + c], b_lo[k][c]);
                atomicMax(&w_obox[slot * 6u + 3u + c], b_hi[k][c]);
            }
        }
    }
}

// The best object split of the binned task (w_obest, w_ocost) and the
// overlap test (w_spatial). Call in uniform control flow.
fn object_sweep(lid: u32, count: u32, live: vec3<bool>) {
    let bins = params.bins;
    if lid < 3u {
        build_tables(0u, lid, bins);
    }
    workgroupBarrier();
    // Object candidates: one thread each.
    let ncand = 3u * (bins - 1u);
    for (var c = lid; c < ncand; c = c + WG) {
        let axis = c / (bins - 1u);
        let i = c % (bins - 1u);
        w_ok[c] = 0u;
        if live[axis] && count > 1u && cand_ok(axis, i) {
            w_cost[c] = cand_cost(axis, i);
            w_ok[c] = 1u;
        }
    }
    workgroupBarrier();
    if lid == 0u {
        var best = 0xffffffffu;
        for (var c = 0u; c < ncand; c = c + 1u) {
            if w_ok[c] == 1u && (best == 0xffffffffu || w_cost[c] < w_cost[best]) {
                best = c;
            }
        }
        w_obest = best;
        var spatial = 0u;
        if best != 0xffffffffu {
            let axis = best / (bins - 1u);
            let i = best % (bins - 1u);
            let l = axis * MAXB + i;
            w_ocost = cand_cost(axis, i);
            let olo = max(p_lo[l], q_lo[l + 1u]);
            let ohi = min(p_hi[l], q_hi[l + 1u]);
            if params.spatial_allowed != 0u && half_area(olo, ohi) > params.min_overlap {
                spatial = 1u;
            }
        }
        w_spatial = spatial;
    }
    workgroupBarrier();
}

// How many of the sbins - 1 planes lie at or below x, and below x, as
// builder::sbvh::bin_range: the planes are non-decreasing, so a binary
// search over them counts exactly what a loop over all would.
fn planes_at_or_below(lo: f32, ext: f32, x: f32) -> u32 {
    var a = 0u;
    var b = params.sbins - 1u;
    while a < b {
        let m = (a + b) / 2u;
        if plane(lo, ext, m) <= x {
            a = m + 1u;
        } else {
            b = m;
        }
    }
    return a;
}

fn planes_below(lo: f32, ext: f32, x: f32) -> u32 {
    var a = 0u;
    var b = params.sbins - 1u;
    while a < b {
        let m = (a + b) / 2u;
        if plane(lo, ext, m) < x {
            a = m + 1u;
        } else {
            b = m;
        }
    }
    return a;
}

// A node's extent kept on its longest axis only (the first of equals),
// the others 0 so they are neither binned nor swept: spatial splits are
// tried on that axis alone, as `spatial_split` in builder/sbvh.rs does.
fn longest_only(e: vec3<f32>) -> vec3<f32> {
    let m = max(e.x, max(e.y, e.z));
    if e.x == m {
        return vec3<f32>(e.x, 0.0, 0.0);
    }
    if e.y == m {
        return vec3<f32>(0.0, e.y, 0.0);
    }
    return vec3<f32>(0.0, 0.0, e.z);
}

// Spatial bins of refs first..end on axis a over the node box's [lo,
// lo + ext] (ext > 0), into the private bins; returns the touched bins
// (some perhaps left empty by their clipped parts).
fn spatial_private(first: u32, end: u32, a: u32, lo: f32, ext: f32) -> u32 {
    var mask = 0u;
    for (var i = first; i < end; i = i + 1u) {
        let r = refs[i];
        let fb = planes_at_or_below(lo, ext, r.min[a]);
        let lb = max(planes_below(lo, ext, r.max[a]), fb);
        let span = (0xffffffffu >> (31u - lb)) & (0xffffffffu << fb);
        clear_private_bins(span & ~mask);
        mask = mask | span;
        b_enter[fb] = b_enter[fb] + 1u;
        b_exit[lb] = b_exit[lb] + 1u;
        var rlo = r.min;
        var rhi = r.max;
        for (var k = fb; k < lb; k = k + 1u) {
            let parts = split_box(r.tri, rlo, rhi, a, plane(lo, ext, k));
            grow_private(k, parts[0], parts[1]);
            rlo = parts[2];
            rhi = parts[3];
        }
        grow_private(lb, rlo, rhi);
    }
    return mask;
}

// Spatial bins of refs first..end over the node box nb_lo + sext.
fn bin_spatial(first: u32, end: u32, lid: u32, nb_lo: vec3<f32>, sext: vec3<f32>) {
    let run = run_of(first, end, lid);
    for (var a = 0u; a < 3u; a = a + 1u) {
        if !(sext[a] > 0.0) || run.x >= run.y {
            continue;
        }
        var m = spatial_private(run.x, run.y, a, nb_lo[a], sext[a]);
        while m != 0u {
            let k = firstTrailingBit(m);
            m = m & (m - 1u);
            let slot = a * MAXB + k;
            atomicAdd(&w_enter[slot], b_enter[k]);
            atomicAdd(&w_exit[slot], b_exit[k]);
            if b_lo[k].x != EMPTY_MIN {
                for (var c = 0u; c < 3u; c = c + 1u) {
                    atomicMin(&w_sbox[slot * 6u + c], b_lo[k][c]);
                    atomicMax(&w_sbox[slot * 6u + 3u + c], b_hi[k][c]);
                }
            }
        }
    }
}

// Sweep tables and candidate costs of the spatial bins. Call in uniform
// control flow.
fn spatial_sweep(lid: u32, do_spatial: u32, sext: vec3<f32>) {
    if do_spatial == 1u && lid < 3u {
        build_tables(1u, lid, params.sbins);
    }
    workgroupBarrier();
    let sc = 3u * (params.sbins - 1u);
    for (var c = lid; do_spatial == 1u && c < sc; c = c + WG) {
        let axis = c / (params.sbins - 1u);
        let i = c % (params.sbins - 1u);
        w_ok[c] = 0u;
        if sext[axis] > 0.0 && cand_ok(axis, i) {
            w_cost[c] = cand_cost(axis, i);
            w_ok[c] = 1u;
        }
    }
    workgroupBarrier();
}

// A task's decision from its object sweep (a leaf, mode 0, until `choose`).
fn object_decision(count: u32, b: array<vec3<f32>, 4>, scale: vec3<f32>) -> Decision {
    var d: Decision;
    d.bmin = b[0];
    d.bmax = b[1];
    d.count = count;
    d.mode = 0u;
    d.cmin = b[2];
    d.o_valid = 0u;
    d.s_valid = 0u;
    d.nl = 0u;
    d.nr = 0u;
    let ob = w_obest;
    if ob != 0xffffffffu {
        d.o_valid = 1u;
        d.o_axis = ob / (params.bins - 1u);
        d.o_bin = ob % (params.bins - 1u);
        d.o_scale = scale[d.o_axis];
        d.o_cost = w_ocost;
    }
    return d;
}

// The best spatial split from `spatial_sweep` into d, if it beats the
// object split and makes progress; returns its estimated duplicates.
fn spatial_decision(d: ptr<function, Decision>, sext: vec3<f32>) -> u32 {
    let sc = 3u * (params.sbins - 1u);
    var best = 0xffffffffu;
    for (var c = 0u; c < sc; c = c + 1u) {
        if w_ok[c] == 1u && (best == 0xffffffffu || w_cost[c] < w_cost[best]) {
            best = c;
        }
    }
    if best == 0xffffffffu {
        return 0u;
    }
    let count = (*d).count;
    let axis = best / (params.sbins - 1u);
    let i = best % (params.sbins - 1u);
    let l = axis * MAXB + i;
    let nl = p_n[l];
    let nr = q_n[l + 1u];
    let cost = cand_cost(axis, i);
    // A side may hold every reference (builder::sbvh: a fan's apex side).
    if !(cost < (*d).o_cost) {
        return 0u;
    }
    (*d).s_valid = 1u;
    (*d).s_axis = axis;
    (*d).s_plane = plane((*d).bmin[axis], sext[axis], i);
    (*d).s_cost = cost;
    (*d).s_lmin = p_lo[l];
    (*d).s_lmax = p_hi[l];
    (*d).s_rmin = q_lo[l + 1u];
    (*d).s_rmax = q_hi[l + 1u];
    (*d).s_nl = nl;
    (*d).s_nr = nr;
    return nl + nr - count;
}

// Per task, before the deciding passes, into two sections of flags of
// n_tasks + 1 words each, scanned next (as one array): its chunk count (0
// unless it is big), and 1 for a medium task, which `decide` takes.
@compute @workgroup_size(256)
fn plan(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = flat_group(wid, nwg) * 256u + lid;
    let n1 = params.n_tasks + 1u;
    if t == 0u {
        flags[params.n_tasks] = 0u;
        flags[n1 + params.n_tasks] = 0u;
        tcount[count_at(0u, params.n_tasks)] = 0u;
    }
    if t >= params.n_tasks {
        return;
    }
    let c = tasks[params.task_in + t].count;
    flags[t] = select(0u, (c + CHUNK - 1u) / CHUNK, c > CHUNK);
    flags[n1 + t] = select(0u, 1u, c > SMALL && c <= CHUNK);
}

// The medium task of rank g, as chunk_task: the scanned flags of plan's
// second section hold each task's rank among them; none past their count.
fn medium_task(g: u32) -> u32 {
    let n1 = params.n_tasks + 1u;
    let base = flags[n1];
    if g >= flags[n1 + params.n_tasks] - base {
        return 0xffffffffu;
    }
    var lo = 0u;
    var hi = params.n_tasks;
    while hi - lo > 1u {
        let mid = (lo + hi) / 2u;
        if flags[n1 + mid] - base <= g {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    return lo;
}

// One workgroup per medium task (more than SMALL, at most CHUNK
// references), by rank: the host dispatches at least as many workgroups as
// there can be medium tasks, the rest return.
@compute @workgroup_size(WG)
fn decide(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let t = medium_task(flat_group(wid, nwg));
    if t == 0xffffffffu {
        return;
    }
    let task = tasks[params.task_in + t];
    let first = params.ref_in + task.start;
    let end = first + task.count;
    clear_object_bins(lid);
    workgroupBarrier();
    bin_bounds(first, end, lid);
    workgroupBarrier();
    let b = read_box();
    let live = live_axes(b[3] - b[2]);
    let scale = bin_scale(b[3] - b[2]);
    if task.count > 1u {
        bin_objects(first, end, lid, b[2], scale, live);
    }
    workgroupBarrier();
    object_sweep(lid, task.count, live);
    let do_spatial = workgroupUniformLoad(&w_spatial);
    let sext = longest_only(b[1] - b[0]);
    if do_spatial == 1u {
        clear_spatial_bins(lid);
    }
    workgroupBarrier();
    if do_spatial == 1u {
        bin_spatial(first, end, lid, b[0], sext);
    }
    workgroupBarrier();
    spatial_sweep(lid, do_spatial, sext);
    if lid == 0u {
        var d = object_decision(task.count, b, scale);
        var dups = 0u;
        if do_spatial == 1u {
            dups = spatial_decision(&d, sext);
        }
        decisions[t] = d;
        tcount[count_at(0u, t)] = dups;
    }
}

// Tasks of at most this many references are decided by `decide_small`,
// one invocation each, with the bins of one axis at a time in private
// memory: no workgroup to set up, no atomics, no barriers. It sweeps only
// the bins it touched (a bit each in a mask): past an untouched bin both
// sides, and so the cost, are the previous plane's, bit for bit, and a
// split is taken only at a strictly lower cost, so the first of equal
// planes wins either way (builder::sbvh::sweep). Boxes are merged as
// `decide` merges them: within a bin by min/max of the order-preserving
// encodings, across bins by f32 min/max in the same order, skipping empty
// bins. Its loops run at most 33,100 iterations at SMALL = 256, well under
// lavapipe's cap of 65535 an invocation (see CHUNK): a reference costs at
// most 4 + 3 × (2 × 5 plane searches + 31 clips), and each of the 6
// binnings at most 32 + 2 × 32 for clearing and sweeping.
const SMALL: u32 = 256u;

// One axis's bins of the task `decide_small` runs: ordered-encoded boxes,
// counts (object) or enters and exits (spatial), and the suffix tables
// (the union and exits of a touched bin and every touched bin after it).
var<private> b_lo: array<vec3<u32>, 32>;
var<private> b_hi: array<vec3<u32>, 32>;
var<private> b_enter: array<u32, 32>;
var<private> b_exit: array<u32, 32>;
var<private> q_lo_p: array<vec3<f32>, 32>;
var<private> q_hi_p: array<vec3<f32>, 32>;
var<private> q_n_p: array<u32, 32>;

fn to_ordered3(v: vec3<f32>) -> vec3<u32> {
    return vec3<u32>(to_ordered(v.x), to_ordered(v.y), to_ordered(v.z));
}

fn from_ordered3(u: vec3<u32>) -> vec3<f32> {
    return vec3<f32>(from_ordered(u.x), from_ordered(u.y), from_ordered(u.z));
}

// Empties the bins in `bits` (newly touched).
fn clear_private_bins(bits: u32) {
    var m = bits;
    while m != 0u {
        let k = firstTrailingBit(m);
        m = m & (m - 1u);
        b_lo[k] = vec3<u32>(EMPTY_MIN);
        b_hi[k] = vec3<u32>(0u);
        b_enter[k] = 0u;
        b_exit[k] = 0u;
    }
}

fn grow_private(k: u32, lo: vec3<f32>, hi: vec3<f32>) {
    if lo.x > hi.x || lo.y > hi.y || lo.z > hi.z {
        return; // an empty part adds nothing (grow_sp)
    }
    b_lo[k] = min(b_lo[k], to_ordered3(lo));
    b_hi[k] = max(b_hi[k], to_ordered3(hi));
}

// The best plane of one axis's touched bins `mask`, as build_tables and
// cand_cost compute it: (found, last left bin, left box, its count, right
// box, its count, cost) in Sweep.
struct Sweep {
    found: bool,
    bin: u32,
    cost: f32,
    lo: vec3<f32>,
    hi: vec3<f32>,
    n: u32,
    rlo: vec3<f32>,
    rhi: vec3<f32>,
    rn: u32,
}

fn sweep_private(mask: u32) -> Sweep {
    var lo = vec3<f32>(F32_MAX);
    var hi = vec3<f32>(-F32_MAX);
    var n = 0u;
    var m = mask;
    while m != 0u {
        let k = firstLeadingBit(m);
        m = m & ~(1u << k);
        if b_lo[k].x != EMPTY_MIN {
            lo = min(lo, from_ordered3(b_lo[k]));
            hi = max(hi, from_ordered3(b_hi[k]));
        }
        n = n + b_exit[k];
        q_lo_p[k] = lo;
        q_hi_p[k] = hi;
        q_n_p[k] = n;
    }
    var s: Sweep;
    s.found = false;
    lo = vec3<f32>(F32_MAX);
    hi = vec3<f32>(-F32_MAX);
    n = 0u;
    m = mask;
    while m != 0u {
        let k = firstTrailingBit(m);
        m = m & (m - 1u);
        if m == 0u {
            break; // the last touched bin: nothing right of its plane
        }
        if b_lo[k].x != EMPTY_MIN {
            lo = min(lo, from_ordered3(b_lo[k]));
            hi = max(hi, from_ordered3(b_hi[k]));
        }
        n = n + b_enter[k];
        let r = firstTrailingBit(m);
        let rn = q_n_p[r];
        if n > 0u && rn > 0u {
            let cost = half_area(lo, hi) * f32(n) + half_area(q_lo_p[r], q_hi_p[r]) * f32(rn);
            if !s.found || cost < s.cost {
                s = Sweep(true, k, cost, lo, hi, n, q_lo_p[r], q_hi_p[r], rn);
            }
        }
    }
    return s;
}

// One invocation per task of at most SMALL references (a leaf for one);
// the others return. The same decision and duplicates as `decide`.
@compute @workgroup_size(64)
fn decide_small(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = flat_group(wid, nwg) * 64u + lid;
    if t >= params.n_tasks {
        return;
    }
    let task = tasks[params.task_in + t];
    if task.count > SMALL {
        return;
    }
    let first = params.ref_in + task.start;
    let end = first + task.count;
    var d: Decision;
    if task.count == 1u {
        // A leaf: no split has two sides. The decision the bins would
        // give: the ref's box, its centroid, no split.
        let r = refs[first];
        d.bmin = r.min;
        d.bmax = r.max;
        d.count = 1u;
        d.cmin = (r.min + r.max) * 0.5;
        decisions[t] = d;
        tcount[count_at(0u, t)] = 0u;
        return;
    }
    // Node and centroid box (bin_bounds).
    let e = bounds_private(first, end);
    let b = array<vec3<f32>, 4>(from_ordered3(e[0]), from_ordered3(e[1]), from_ordered3(e[2]), from_ordered3(e[3]));
    let live = live_axes(b[3] - b[2]);
    let scale = bin_scale(b[3] - b[2]);
    d.bmin = b[0];
    d.bmax = b[1];
    d.count = task.count;
    d.cmin = b[2];
    // Object bins (bin_objects), an axis at a time; the first best plane.
    var ob: Sweep;
    ob.found = false;
    var oaxis = 0u;
    for (var a = 0u; a < 3u; a = a + 1u) {
        if !live[a] {
            continue;
        }
        let mask = objects_private(first, end, a, b[2][a], scale[a]);
        let s = sweep_private(mask);
        if s.found && (!ob.found || s.cost < ob.cost) {
            ob = s;
            oaxis = a;
        }
    }
    var dups = 0u;
    if ob.found {
        d.o_valid = 1u;
        d.o_axis = oaxis;
        d.o_bin = ob.bin;
        d.o_scale = scale[oaxis];
        d.o_cost = ob.cost;
        // The overlap test (object_sweep).
        let olo = max(ob.lo, ob.rlo);
        let ohi = min(ob.hi, ob.rhi);
        if params.spatial_allowed != 0u && half_area(olo, ohi) > params.min_overlap {
            dups = small_spatial(&d, first, end);
        }
    }
    decisions[t] = d;
    tcount[count_at(0u, t)] = dups;
}

// decide_small's spatial bins (bin_spatial) and best spatial split
// (spatial_decision) into d; returns its estimated duplicates.
fn small_spatial(d: ptr<function, Decision>, first: u32, end: u32) -> u32 {
    let nb_lo = (*d).bmin;
    let sext = longest_only((*d).bmax - (*d).bmin);
    var sb: Sweep;
    sb.found = false;
    var saxis = 0u;
    for (var a = 0u; a < 3u; a = a + 1u) {
        if !(sext[a] > 0.0) {
            continue;
        }
        let mask = spatial_private(first, end, a, nb_lo[a], sext[a]);
        let s = sweep_private(mask);
        if s.found && (!sb.found || s.cost < sb.cost) {
            sb = s;
            saxis = a;
        }
    }
    let count = (*d).count;
    if !sb.found || !(sb.cost < (*d).o_cost) {
        return 0u;
    }
    (*d).s_valid = 1u;
    (*d).s_axis = saxis;
    (*d).s_plane = plane(nb_lo[saxis], sext[saxis], sb.bin);
    (*d).s_cost = sb.cost;
    (*d).s_lmin = sb.lo;
    (*d).s_lmax = sb.hi;
    (*d).s_rmin = sb.rlo;
    (*d).s_rmax = sb.rhi;
    (*d).s_nl = sb.n;
    (*d).s_nr = sb.rn;
    return sb.n + sb.rn - count;
}

// The task of big chunk g: flags holds the scanned chunk counts, so the t
// with flags[t] <= g < flags[t + 1].
fn chunk_task(g: u32) -> u32 {
    var lo = 0u;
    var hi = params.n_tasks;
    while hi - lo > 1u {
        let mid = (lo + hi) / 2u;
        if flags[mid] <= g {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    return lo;
}

// Chunk g's task and its references: (t, first, end, chunk within task).
fn chunk_of(g: u32) -> vec4<u32> {
    let t = chunk_task(g);
    let task = tasks[params.task_in + t];
    let j = g - flags[t];
    let first = params.ref_in + task.start + j * CHUNK;
    let end = min(params.ref_in + task.start + task.count, first + CHUNK);
    return vec4<u32>(t, first, end, j);
}

// Task t's node and centroid box, merged from its chunks' records, into w_box.
fn merge_box(t: u32, lid: u32) {
    for (var k = lid; k < 12u; k = k + WG) {
        let low = k % 6u < 3u;
        var v = select(0u, EMPTY_MIN, low);
        for (var c = flags[t]; c < flags[t + 1u]; c = c + 1u) {
            let x = tcount[part_at(c) + k];
            v = select(max(v, x), min(v, x), low);
        }
        atomicStore(&w_box[k], v);
    }
}

// Bin word w of task t's chunk records merged: a count summed, a box
// word by min (`low`, a bin's first 3 of 6) or max.
fn merged_word(t: u32, w: u32, is_box: bool, low: bool) -> u32 {
    var v = select(0u, select(0u, EMPTY_MIN, low), is_box);
    for (var c = flags[t]; c < flags[t + 1u]; c = c + 1u) {
        let x = tcount[part_at(c) + 12u + w];
        if !is_box {
            v = v + x;
        } else if low {
            v = min(v, x);
        } else {
            v = max(v, x);
        }
    }
    return v;
}

// Big tasks, pass 1: each chunk's node and centroid box.
@compute @workgroup_size(WG)
fn big_bounds(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = flat_group(wid, nwg);
    if g >= flags[params.n_tasks] {
        return;
    }
    let c = chunk_of(g);
    for (var k = lid; k < 12u; k = k + WG) {
        atomicStore(&w_box[k], select(0u, EMPTY_MIN, k % 6u < 3u));
    }
    workgroupBarrier();
    bin_bounds(c.y, c.z, lid);
    workgroupBarrier();
    for (var k = lid; k < 12u; k = k + WG) {
        tcount[part_at(g) + k] = atomicLoad(&w_box[k]);
    }
}

// Big tasks, pass 2: each chunk's object bins over the task's centroid box.
@compute @workgroup_size(WG)
fn big_object_bins(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = flat_group(wid, nwg);
    if g >= flags[params.n_tasks] {
        return;
    }
    let c = chunk_of(g);
    clear_object_bins(lid);
    workgroupBarrier();
    merge_box(c.x, lid);
    workgroupBarrier();
    let b = read_box();
    bin_objects(c.y, c.z, lid, b[2], bin_scale(b[3] - b[2]), live_axes(b[3] - b[2]));
    workgroupBarrier();
    let base = part_at(g) + 12u;
    for (var k = lid; k < 96u; k = k + WG) {
        tcount[base + k] = atomicLoad(&w_cnt[k]);
    }
    for (var k = lid; k < 576u; k = k + WG) {
        tcount[base + 96u + k] = atomicLoad(&w_obox[k]);
    }
}

// Big tasks, pass 3, a workgroup per task (its first chunk's): the merged
// object bins' best split and the overlap test. A task without a spatial
// split to try is decided here; else its decision is marked mode 1 for
// passes 4 and 5.
@compute @workgroup_size(WG)
fn big_object_split(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = flat_group(wid, nwg);
    if g >= flags[params.n_tasks] {
        return;
    }
    let c = chunk_of(g);
    if c.w != 0u {
        return;
    }
    let t = c.x;
    merge_box(t, lid);
    for (var k = lid; k < 96u; k = k + WG) {
        atomicStore(&w_cnt[k], merged_word(t, k, false, false));
    }
    for (var k = lid; k < 576u; k = k + WG) {
        atomicStore(&w_obox[k], merged_word(t, 96u + k, true, k % 6u < 3u));
    }
    workgroupBarrier();
    let b = read_box();
    let count = tasks[params.task_in + t].count;
    let live = live_axes(b[3] - b[2]);
    object_sweep(lid, count, live);
    if lid == 0u {
        var d = object_decision(count, b, bin_scale(b[3] - b[2]));
        d.mode = w_spatial;
        decisions[t] = d;
        tcount[count_at(0u, t)] = 0u;
    }
}

// Big tasks, pass 4: each chunk's spatial bins, for tasks marked in pass 3.
@compute @workgroup_size(WG)
fn big_spatial_bins(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = flat_group(wid, nwg);
    if g >= flags[params.n_tasks] {
        return;
    }
    let c = chunk_of(g);
    let d = decisions[c.x];
    if d.mode != 1u {
        return;
    }
    clear_spatial_bins(lid);
    workgroupBarrier();
    bin_spatial(c.y, c.z, lid, d.bmin, longest_only(d.bmax - d.bmin));
    workgroupBarrier();
    let base = part_at(g) + 12u;
    for (var k = lid; k < 96u; k = k + WG) {
        tcount[base + k] = atomicLoad(&w_enter[k]);
        tcount[base + 96u + k] = atomicLoad(&w_exit[k]);
    }
    for (var k = lid; k < 576u; k = k + WG) {
        tcount[base + 192u + k] = atomicLoad(&w_sbox[k]);
    }
}

// Big tasks, pass 5, a workgroup per marked task: the merged spatial
// bins' best split, and the decision.
@compute @workgroup_size(WG)
fn big_spatial_split(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = flat_group(wid, nwg);
    if g >= flags[params.n_tasks] {
        return;
    }
    let c = chunk_of(g);
    let t = c.x;
    var d = decisions[t];
    if c.w != 0u || d.mode != 1u {
        return;
    }
    for (var k = lid; k < 96u; k = k + WG) {
        atomicStore(&w_enter[k], merged_word(t, k, false, false));
        atomicStore(&w_exit[k], merged_word(t, 96u + k, false, false));
    }
    for (var k = lid; k < 576u; k = k + WG) {
        atomicStore(&w_sbox[k], merged_word(t, 192u + k, true, k % 6u < 3u));
    }
    workgroupBarrier();
    let sext = longest_only(d.bmax - d.bmin);
    spatial_sweep(lid, 1u, sext);
    if lid == 0u {
        d.mode = 0u;
        let dups = spatial_decision(&d, sext);
        decisions[t] = d;
        tcount[count_at(0u, t)] = dups;
    }
}

@compute @workgroup_size(256)
fn choose(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = flat_group(wid, nwg) * 256u + lid;
    if t >= params.n_tasks {
        return;
    }
    var d = decisions[t];
    let before = tcount[count_at(0u, t + 1u)];
    var chosen = 0u;
    var cost = 0.0;
    if d.s_valid == 1u && params.total_refs + before <= params.max_refs {
        chosen = 2u;
        cost = d.s_cost;
    } else if d.o_valid == 1u {
        chosen = 1u;
        cost = d.o_cost;
    }
    let area = half_area(d.bmin, d.bmax);
    var leaf = false;
    if chosen == 0u {
        leaf = d.count <= params.max_leaf || d.count == 1u;
    } else {
        leaf = d.count <= params.max_leaf && area * f32(d.count) <= area + cost;
    }
    if leaf {
        d.mode = 0u;
    } else if chosen == 0u {
        d.mode = 3u;
    } else {
        d.mode = chosen;
    }
    decisions[t] = d;
}

// Which side(s) ref i goes to under its task's split: bit 0 left, bit 1
// right. Object: by centroid bin. Spatial: wholly on one side, or a
// straddler kept whole on one side when cheaper (unsplitting), or clipped
// into both (each only if its part is not empty).
fn sides(r: Ref, d: Decision) -> u32 {
    if d.mode == 1u {
        let c = (r.min[d.o_axis] + r.max[d.o_axis]) * 0.5;
        let k = min(params.bins - 1u, u32((c - d.cmin[d.o_axis]) * d.o_scale));
        return select(2u, 1u, k <= d.o_bin);
    }
    let a = d.s_axis;
    let p = d.s_plane;
    if r.max[a] <= p && r.min[a] < p {
        return 1u;
    }
    if r.min[a] >= p {
        return 2u;
    }
    let al = half_area(d.s_lmin, d.s_lmax);
    let ar = half_area(d.s_rmin, d.s_rmax);
    let nl = f32(d.s_nl);
    let nr = f32(d.s_nr);
    let dup = al * nl + ar * nr;
    let all_left = half_area(min(d.s_lmin, r.min), max(d.s_lmax, r.max)) * nl + ar * (nr - 1.0);
    let all_right = al * (nl - 1.0) + half_area(min(d.s_rmin, r.min), max(d.s_rmax, r.max)) * nr;
    if all_left < dup && all_left <= all_right {
        return 1u;
    }
    if all_right < dup {
        return 2u;
    }
    let parts = split_box(r.tri, r.min, r.max, a, p);
    var s = 0u;
    if !(parts[0].x > parts[1].x || parts[0].y > parts[1].y || parts[0].z > parts[1].z) {
        s = s | 1u;
    }
    if !(parts[2].x > parts[3].x || parts[2].y > parts[3].y || parts[2].z > parts[3].z) {
        s = s | 2u;
    }
    return s | 4u; // 4: duplicated, boxes are the clipped parts
}

@compute @workgroup_size(256)
fn mark(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let n1 = params.n_refs + 1u;
    if i == 0u {
        flags[params.n_refs] = 0u;
        flags[n1 + params.n_refs] = 0u;
    }
    if i >= params.n_refs {
        return;
    }
    let r = refs[params.ref_in + i];
    let d = decisions[r.task];
    var s = 0u;
    if d.mode == 1u || d.mode == 2u {
        s = sides(r, d);
    }
    flags[i] = s & 1u;
    flags[n1 + i] = (s >> 1u) & 1u;
}

@compute @workgroup_size(256)
fn finalize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = flat_group(wid, nwg) * 256u + lid;
    if t == 0u {
        tcount[count_at(1u, params.n_tasks)] = 0u;
        tcount[count_at(2u, params.n_tasks)] = 0u;
        tcount[count_at(3u, params.n_tasks)] = 0u;
    }
    if t >= params.n_tasks {
        return;
    }
    var d = decisions[t];
    let task = tasks[params.task_in + t];
    let n1 = params.n_refs + 1u;
    if d.mode == 1u || d.mode == 2u {
        d.nl = flags[task.start + task.count] - flags[task.start];
        d.nr = flags[n1 + task.start + task.count] - flags[n1 + task.start];
        if d.nl == 0u || d.nr == 0u {
            d.mode = 3u;
        }
    }
    if d.mode == 3u {
        d.nl = d.count / 2u;
        d.nr = d.count - d.nl;
    }
    let split = d.mode != 0u;
    tcount[count_at(1u, t)] = select(0u, d.nl + d.nr, split);
    tcount[count_at(2u, t)] = select(d.count, 0u, split);
    tcount[count_at(3u, t)] = select(0u, 1u, split);
    decisions[t] = d;
}

struct Offsets {
    out: u32,
    leaf: u32,
    split: u32,
}

// Task t's offsets: sections 1 to 3 are scanned as one array, so each
// section's first sum is subtracted.
fn offsets(t: u32) -> Offsets {
    return Offsets(
        tcount[count_at(1u, t)] - tcount[count_at(1u, 0u)],
        tcount[count_at(2u, t)] - tcount[count_at(2u, 0u)],
        tcount[count_at(3u, t)] - tcount[count_at(3u, 0u)],
    );
}

@compute @workgroup_size(256)
fn emit(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let t = flat_group(wid, nwg) * 256u + lid;
    if t == 0u {
        let all = offsets(params.n_tasks);
        let base = totals_at();
        tcount[base] = all.out;
        tcount[base + 1u] = all.leaf;
        tcount[base + 2u] = all.split;
    }
    if t >= params.n_tasks {
        return;
    }
    let d = decisions[t];
    let task = tasks[params.task_in + t];
    let o = offsets(t);
    if d.mode == 0u {
        nodes[task.node] = Node(d.bmin, params.leaf_base + o.leaf, d.bmax, d.count);
        return;
    }
    let child = params.node_base + 2u * o.split;
    nodes[task.node] = Node(d.bmin, child, d.bmax, 0u);
    tasks[params.task_out + 2u * o.split] = Task(o.out, d.nl, child, 0u);
    tasks[params.task_out + 2u * o.split + 1u] = Task(o.out + d.nl, d.nr, child + 1u, 0u);
}

@compute @workgroup_size(256)
fn scatter(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if i >= params.n_refs {
        return;
    }
    let r = refs[params.ref_in + i];
    let t = r.task;
    let d = decisions[t];
    let task = tasks[params.task_in + t];
    let o = offsets(t);
    let local = i - task.start;
    if d.mode == 0u {
        leaf_out[params.leaf_base + o.leaf + local] = r;
        return;
    }
    let left_task = 2u * o.split;
    if d.mode == 3u {
        var x = r;
        x.task = left_task + select(0u, 1u, local >= d.nl);
        refs[params.ref_out + o.out + local] = x;
        return;
    }
    let s = sides(r, d);
    let n1 = params.n_refs + 1u;
    var lbox = array<vec3<f32>, 4>(r.min, r.max, r.min, r.max);
    if (s & 4u) != 0u {
        lbox = split_box(r.tri, r.min, r.max, d.s_axis, d.s_plane);
    }
    if (s & 1u) != 0u {
        let rank = flags[i] - flags[task.start];
        refs[params.ref_out + o.out + rank] = Ref(lbox[0], r.tri, lbox[1], left_task);
    }
    if (s & 2u) != 0u {
        let rank = flags[n1 + i] - flags[n1 + task.start];
        refs[params.ref_out + o.out + d.nl + rank] = Ref(lbox[2], r.tri, lbox[3], left_task + 1u);
    }
}

// The indirect dispatches' slots in Ctrl.args (builder::sbvh::ARG_*).
const ARG_PER_TASK: u32 = 0u;
const ARG_SMALL: u32 = 1u;
const ARG_WIDE: u32 = 2u;
const ARG_NARROW: u32 = 3u;
const ARG_BIG: u32 = 4u;
const ARG_PER_REF: u32 = 5u;
// The scans' slots in Ctrl.scans (builder::sbvh::SCAN_*): plan's flags,
// the duplicates, mark's flags, the task counts (sections 1 to 3).
const SCAN_PLAN: u32 = 0u;
const SCAN_DUPS: u32 = 1u;
const SCAN_MARK: u32 = 2u;
const SCAN_COUNTS: u32 = 3u;
// gpu::scan::{BLOCK, MAX_LEVELS}.
const SCAN_BLOCK: u32 = 1024u;
const SCAN_LEVELS: u32 = 4u;

fn div_up(a: u32, b: u32) -> u32 {
    return a / b + select(0u, 1u, a % b != 0u);
}

// `g` workgroups as GpuContext::dispatch lays them out: 2-D past max_wg.
fn set_groups(word: u32, g: u32, which: u32) {
    let x = min(g, tcount[CTRL_MAX_WG]);
    var y = 0u;
    if x > 0u {
        y = div_up(g, x);
    }
    let at = select(CTRL_SCANS, CTRL_ARGS, which == 0u) + word;
    tcount[at] = x;
    tcount[at + 1u] = y;
    tcount[at + 2u] = 1u;
}

// Scan `s` over `n` words from `offset`, as gpu::scan::record_at recurses:
// each level scans the block sums of the one before.
fn set_scan(s: u32, n: u32, offset: u32) {
    var m = n;
    for (var l = 0u; l < SCAN_LEVELS; l = l + 1u) {
        let w = 8u * (s * SCAN_LEVELS + l);
        let deeper = l + 1u < tcount[CTRL_SCAN_DEPTH + s];
        tcount[CTRL_SCANS + w] = m;
        tcount[CTRL_SCANS + w + 1u] = select(0u, 1u, deeper);
        tcount[CTRL_SCANS + w + 2u] = select(0u, offset, l == 0u);
        let g = div_up(m, SCAN_BLOCK);
        set_groups(w + 4u, g, 1u);
        m = g;
    }
}

// The workgroup counts of level `p`'s passes, as the host dispatched them
// when it read each level's totals back; none once no task is left.
fn arm_level(p: Params) {
    let t = p.n_tasks;
    let r = p.n_refs;
    let medium = min(t, r / (SMALL + 1u));
    // `decide` one subgroup wide for levels of small tasks (under 256
    // references on average: r < 256 t).
    let narrow = r / 256u < t;
    set_groups(4u * ARG_PER_TASK, div_up(t, 256u), 0u);
    set_groups(4u * ARG_SMALL, div_up(t, 64u), 0u);
    set_groups(4u * ARG_WIDE, select(medium, 0u, narrow), 0u);
    set_groups(4u * ARG_NARROW, select(0u, medium, narrow), 0u);
    set_groups(4u * ARG_BIG, select(0u, div_up(2u * r, CHUNK), r > CHUNK), 0u);
    set_groups(4u * ARG_PER_REF, div_up(r, 256u), 0u);
    let live = t > 0u;
    set_scan(SCAN_PLAN, select(0u, 2u * (t + 1u), live), 0u);
    set_scan(SCAN_DUPS, select(0u, t + 1u, live), CTRL_WORDS);
    set_scan(SCAN_MARK, select(0u, 2u * (r + 1u), live), 0u);
    set_scan(SCAN_COUNTS, select(0u, 3u * (t + 1u), live), CTRL_WORDS + t + 1u);
}

// Level 0's counts, from the parameters the host wrote.
@compute @workgroup_size(1)
fn arm() {
    arm_level(params);
}

@compute @workgroup_size(1)
fn advance() {
    if params.n_tasks == 0u {
        return;
    }
    let base = totals_at();
    let out = tcount[base];
    let leaves = tcount[base + 1u];
    let splits = tcount[base + 2u];
    var q = params;
    let level = tcount[CTRL_LEVEL] + 1u;
    q.n_tasks = 2u * splits;
    q.n_refs = out;
    q.ref_in = params.ref_out;
    q.ref_out = params.ref_in;
    q.task_in = params.task_out;
    q.task_out = params.task_in;
    q.leaf_base = params.leaf_base + leaves;
    q.node_base = params.node_base + 2u * splits;
    q.total_refs = q.leaf_base + out;
    q.spatial_allowed = select(0u, 1u, q.total_refs < params.max_refs && level < 64u);
    if q.total_refs > params.max_refs || q.node_base > 2u * params.max_refs {
        tcount[CTRL_FAILED] = level;
        tcount[CTRL_OVER] = q.total_refs;
        q.n_tasks = 0u;
        q.n_refs = 0u;
    }
    tcount[CTRL_LEVEL] = level;
    tcount[0u] = q.n_tasks;
    tcount[1u] = q.n_refs;
    tcount[2u] = q.ref_in;
    tcount[3u] = q.ref_out;
    tcount[4u] = q.task_in;
    tcount[5u] = q.task_out;
    tcount[6u] = q.leaf_base;
    tcount[7u] = q.node_base;
    tcount[8u] = q.total_refs;
    tcount[14u] = q.spatial_allowed;
    arm_level(q);
}
