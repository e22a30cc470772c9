// Stage 5: one block's SBVH, one tree level per round of these passes; the
// same algorithm as builder::sbvh on the CPU (see its module doc).
//   decide    one workgroup per task: bounds, centroid bounds, object bins,
//             the best object split, the overlap test, spatial bins with
//             triangles clipped to the planes, the best spatial split.
//             Bins are workgroup atomics (counts, and min/max of
//             order-preserving integer encodings), so the result does not
//             depend on thread order. Writes its estimated duplicates.
//   choose    per task, after a scan of the duplicates: spatial if the
//             budget allows, else object; leaf or split.
//   flags     per ref: goes left, right or both (unsplitting, clipping).
//   finalize  per task, after a scan of the flags: side counts; a split
//             with an empty side halves in order instead.
//   emit      per task, after a scan of the task counts: the node, its
//             children's tasks, and the level's totals.
//   scatter   per ref: to its leaf's slot, or to its child's range.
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
// section k (0 duplicates, 1 references out, 2 leaf references, 3 splits)
// holds n_tasks + 1 words, a task's count and then the scanned total; the
// level's totals (Offsets) follow the four sections.
fn count_at(k: u32, t: u32) -> u32 {
    return k * (params.n_tasks + 1u) + t;
}

fn totals_at() -> u32 {
    return count_at(4u, 0u);
}
@group(0) @binding(7) var<storage, read_write> leaf_out: array<Ref>;
@group(0) @binding(8) var<storage, read_write> nodes: array<Node>;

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

fn split_box(t: u32, lo: vec3<f32>, hi: vec3<f32>, axis: u32, p: f32) -> array<vec3<f32>, 4> {
    var lmin = vec3<f32>(F32_MAX);
    var lmax = vec3<f32>(-F32_MAX);
    var rmin = vec3<f32>(F32_MAX);
    var rmax = vec3<f32>(-F32_MAX);
    for (var e = 0u; e < 3u; e = e + 1u) {
        let u = vert(t, e);
        let w = vert(t, (e + 1u) % 3u);
        let cu = u[axis];
        let cw = w[axis];
        if cu <= p {
            lmin = min(lmin, u);
            lmax = max(lmax, u);
        }
        if cu >= p {
            rmin = min(rmin, u);
            rmax = max(rmax, u);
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
            lmin = min(lmin, xl);
            lmax = max(lmax, xh);
            rmin = min(rmin, xl);
            rmax = max(rmax, xh);
        }
    }
    lmin = max(lmin, lo);
    lmax = min(lmax, hi);
    rmin = max(rmin, lo);
    rmax = min(rmax, hi);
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

@compute @workgroup_size(WG)
fn decide(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let t = flat_group(wid, nwg);
    if t >= params.n_tasks {
        return;
    }
    let task = tasks[params.task_in + t];
    let first = params.ref_in + task.start;
    let end = first + task.count;
    for (var k = lid; k < 576u; k = k + WG) {
        init_box(k / 6u, k % 6u);
        atomicStore(&w_sbox[k], select(0u, EMPTY_MIN, k % 6u < 3u));
    }
    for (var k = lid; k < 96u; k = k + WG) {
        atomicStore(&w_cnt[k], 0u);
        atomicStore(&w_enter[k], 0u);
        atomicStore(&w_exit[k], 0u);
    }
    for (var k = lid; k < 12u; k = k + WG) {
        atomicStore(&w_box[k], select(0u, EMPTY_MIN, k % 6u < 3u));
    }
    workgroupBarrier();
    for (var i = first + lid; i < end; i = i + WG) {
        let r = refs[i];
        let c = (r.min + r.max) * 0.5;
        for (var a = 0u; a < 3u; a = a + 1u) {
            atomicMin(&w_box[a], to_ordered(r.min[a]));
            atomicMax(&w_box[3u + a], to_ordered(r.max[a]));
            atomicMin(&w_box[6u + a], to_ordered(c[a]));
            atomicMax(&w_box[9u + a], to_ordered(c[a]));
        }
    }
    workgroupBarrier();
    var nb_lo = vec3<f32>(0.0);
    var nb_hi = vec3<f32>(0.0);
    var cb_lo = vec3<f32>(0.0);
    var cb_hi = vec3<f32>(0.0);
    for (var a = 0u; a < 3u; a = a + 1u) {
        nb_lo[a] = from_ordered(atomicLoad(&w_box[a]));
        nb_hi[a] = from_ordered(atomicLoad(&w_box[3u + a]));
        cb_lo[a] = from_ordered(atomicLoad(&w_box[6u + a]));
        cb_hi[a] = from_ordered(atomicLoad(&w_box[9u + a]));
    }
    let bins = params.bins;
    let ext = cb_hi - cb_lo;
    var scale = vec3<f32>(0.0);
    var live = vec3<bool>(false);
    for (var a = 0u; a < 3u; a = a + 1u) {
        live[a] = ext[a] > 0.0;
        if live[a] {
            scale[a] = f32(bins) / ext[a];
        }
    }
    if task.count > 1u {
        for (var i = first + lid; i < end; i = i + WG) {
            let r = refs[i];
            let c = (r.min + r.max) * 0.5;
            for (var a = 0u; a < 3u; a = a + 1u) {
                if live[a] {
                    let k = min(bins - 1u, u32((c[a] - cb_lo[a]) * scale[a]));
                    atomicAdd(&w_cnt[a * MAXB + k], 1u);
                    grow_obj(a * MAXB + k, r.min, r.max);
                }
            }
        }
    }
    workgroupBarrier();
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
        if live[axis] && task.count > 1u && cand_ok(axis, i) {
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
    let do_spatial = workgroupUniformLoad(&w_spatial);
    let sext = nb_hi - nb_lo;
    if do_spatial == 1u {
        let sb = params.sbins;
        for (var i = first + lid; i < end; i = i + WG) {
            let r = refs[i];
            for (var a = 0u; a < 3u; a = a + 1u) {
                if !(sext[a] > 0.0) {
                    continue;
                }
                var fb = 0u;
                var lb = 0u;
                for (var k = 0u; k + 1u < sb; k = k + 1u) {
                    let p = plane(nb_lo[a], sext[a], k);
                    fb = fb + select(0u, 1u, p <= r.min[a]);
                    lb = lb + select(0u, 1u, p < r.max[a]);
                }
                lb = max(lb, fb);
                atomicAdd(&w_enter[a * MAXB + fb], 1u);
                atomicAdd(&w_exit[a * MAXB + lb], 1u);
                var rlo = r.min;
                var rhi = r.max;
                for (var k = fb; k < lb; k = k + 1u) {
                    let parts = split_box(r.tri, rlo, rhi, a, plane(nb_lo[a], sext[a], k));
                    grow_sp(a * MAXB + k, parts[0], parts[1]);
                    rlo = parts[2];
                    rhi = parts[3];
                }
                grow_sp(a * MAXB + lb, rlo, rhi);
            }
        }
    }
    workgroupBarrier();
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
    if lid == 0u {
        var d: Decision;
        d.bmin = nb_lo;
        d.bmax = nb_hi;
        d.count = task.count;
        d.mode = 0u;
        d.cmin = cb_lo;
        d.o_valid = 0u;
        d.s_valid = 0u;
        d.nl = 0u;
        d.nr = 0u;
        let ob = w_obest;
        if ob != 0xffffffffu {
            d.o_valid = 1u;
            d.o_axis = ob / (bins - 1u);
            d.o_bin = ob % (bins - 1u);
            d.o_scale = scale[d.o_axis];
            d.o_cost = w_ocost;
        }
        var dups = 0u;
        if do_spatial == 1u {
            var best = 0xffffffffu;
            for (var c = 0u; c < sc; c = c + 1u) {
                if w_ok[c] == 1u && (best == 0xffffffffu || w_cost[c] < w_cost[best]) {
                    best = c;
                }
            }
            if best != 0xffffffffu {
                let axis = best / (params.sbins - 1u);
                let i = best % (params.sbins - 1u);
                let l = axis * MAXB + i;
                let nl = p_n[l];
                let nr = q_n[l + 1u];
                let cost = cand_cost(axis, i);
                if cost < d.o_cost && nl < task.count && nr < task.count {
                    d.s_valid = 1u;
                    d.s_axis = axis;
                    d.s_plane = plane(nb_lo[axis], sext[axis], i);
                    d.s_cost = cost;
                    d.s_lmin = p_lo[l];
                    d.s_lmax = p_hi[l];
                    d.s_rmin = q_lo[l + 1u];
                    d.s_rmax = q_hi[l + 1u];
                    d.s_nl = nl;
                    d.s_nr = nr;
                    dups = nl + nr - task.count;
                }
            }
        }
        decisions[t] = d;
        tcount[count_at(0u, t)] = dups;
        if t == 0u {
            tcount[count_at(0u, params.n_tasks)] = 0u;
        }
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
