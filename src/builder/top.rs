//! Stage 6: the top-level tree over the block roots, built one of two
//! ways ([`TopMethod`]), both in the same node layout (below), which the
//! file stores and the tracer reads alike.
//!
//! **SAH** (the default): a top-down full sweep over the block boxes on
//! the host, for both backends. A deliberate host stage: the top level has
//! one leaf a block (hundreds to thousands of boxes), so a sweep costs
//! milliseconds, and it chooses the tree that the MLBVH SAH actually
//! charges (docs/FORMAT.md: the top contributes the sum of its inner
//! nodes' areas; the blocks' sums do not depend on it).
//!
//! **LBVH** (paper §2.4; Karras 2012). GPU: `shaders/top.wgsl`; CPU twin
//! below; both give the same nodes, bit for bit.
//!
//! 1. Morton codes of the block boxes' centres (63-bit, quantised in the
//!    centres' bounds), sorted with the block index as the value (so ties
//!    break by index).
//! 2. The binary radix tree: every internal node i finds its key range and
//!    split independently (Karras), with the block index extending equal
//!    codes.
//! 3. Layout without a pass over the tree: internal node i's two children
//!    sit at slots 2i+1 and 2i+2 (the root, internal 0, at slot 0), so
//!    children are adjacent and every node's slot is known locally.
//! 4. Refit: each leaf folds its box into every ancestor with atomic
//!    min/max on order-preserving integer encodings of the floats, which
//!    needs no ordering between threads and is exact.
//!
//! **Layout**, either way: `2 × blocks − 1` nodes, the root at 0, an inner
//! node's children adjacent at `first` and `first + 1`, a leaf `count ==
//! 1` with `first` = its block.

use super::bounds::{self, GpuBox};
use super::morton::Quantizer;
use crate::bvh::{Aabb, Node};
use crate::device::Device;
use crate::error::Result;
use crate::gpu::shaders::{self, top};
use crate::gpu::{GpuContext, sort};

/// The quantiser for the block centres, in their bounds (reduced from
/// [`bounds::EMPTY`], as the centroid bounds are).
fn quantizer(boxes: &[Aabb]) -> Quantizer {
    Quantizer::new(&boxes.iter().fold(bounds::EMPTY, |cb, b| cb.grow(b.centroid())))
}

/// How the top-level tree is built.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub enum TopMethod {
    /// A full SAH sweep over the block boxes on the host ([`build_sah`]),
    /// whatever the device. Measured on `Architecture::new(1_000_000, 1)`
    /// (README, "Top level"), its SAH is below the LBVH's.
    #[default]
    Sah,
    /// The Morton LBVH of the paper on the device ([`build_gpu`] or its
    /// twin [`build_cpu`]).
    Lbvh,
}

/// Builds the top-level tree over `boxes` with `method`: on the host by
/// SAH, or the LBVH on `device` ([`build_gpu`] or [`build_cpu`]).
pub fn build(device: &Device, boxes: &[Aabb], method: TopMethod) -> Result<Vec<Node>> {
    match (method, device) {
        (TopMethod::Sah, _) => Ok(build_sah(boxes)),
        (TopMethod::Lbvh, Device::Gpu(ctx)) => build_gpu(ctx, boxes),
        (TopMethod::Lbvh, Device::Cpu { .. }) => Ok(build_cpu(boxes)),
    }
}

/// Above this many boxes a node is split on [`SAH_BINS`] bins a axis; at
/// or below it, by a full sweep over every split position.
const SAH_SWEEP_MAX: usize = 4096;
const SAH_BINS: usize = 256;

/// Half surface area in f64 (empty: 0).
fn half_area(b: &Aabb) -> f64 {
    if b.min.cmpgt(b.max).any() { 0.0 } else { crate::bvh::half_area_f64(b) }
}

/// Builds the top-level tree over `boxes` top-down by the surface area
/// heuristic: each node splits its blocks, ordered by box centre along
/// one axis, where `A(left) (|left| - 1) + A(right) (|right| - 1)` is
/// least (a side's area times the inner nodes it will hold: the sum the
/// MLBVH SAH charges); ties go to the more even split, then the lower
/// axis. The same sweep weighted by `|left|`, `|right|` (the usual SAH)
/// and the LBVH ([`build_cpu`]) are built too, and the tree whose inner
/// nodes' areas sum least is kept, so it is never worse than the LBVH.
/// Deterministic; same layout as [`build_cpu`].
///
/// ```
/// use mlbvh::bvh::Aabb; use glam::Vec3;
/// let boxes: Vec<Aabb> = (0..10)
///     .map(|i| Aabb { min: Vec3::splat(i as f32), max: Vec3::splat(i as f32 + 1.5) })
///     .collect();
/// let top = mlbvh::builder::top::build_sah(&boxes);
/// assert_eq!(top.len(), 19);
/// assert_eq!(top[0].aabb(), Aabb { min: Vec3::ZERO, max: Vec3::splat(10.5) });
/// ```
pub fn build_sah(boxes: &[Aabb]) -> Vec<Node> {
    // The sweep's cost is an estimate of the sum below a split; on a few
    // blocks the other weighting, or even the LBVH, can come out lower.
    // All three are cheap at this size: keep the least sum, the first on
    // a tie.
    let inner = |t: &[Node]| t.iter().filter(|n| !n.is_leaf()).map(|n| half_area(&n.aabb())).sum::<f64>();
    let mut best = sweep(boxes, 1);
    let mut least = inner(&best);
    for t in [sweep(boxes, 0), build_cpu(boxes)] {
        let c = inner(&t);
        if c < least {
            (best, least) = (t, c);
        }
    }
    best
}

/// [`build_sah`]'s top-down sweep, with each side's count less
/// `discount` as its weight.
fn sweep(boxes: &[Aabb], discount: usize) -> Vec<Node> {
    let n = boxes.len();
    if n == 0 {
        return Vec::new();
    }
    let leaf = |b: u32| {
        let a = boxes[b as usize];
        Node { min: a.min.to_array(), first: b, max: a.max.to_array(), count: 1 }
    };
    let mut nodes = vec![Node::default(); 2 * n - 1];
    let mut order: Vec<u32> = (0..n as u32).collect();
    let centre = |b: u32, axis: usize| boxes[b as usize].centroid()[axis];
    // (slot, range of `order`): nodes still to split.
    let mut todo = vec![(0usize, 0usize, n)];
    let mut next = 1usize;
    let mut right_areas = Vec::new();
    while let Some((slot, lo, hi)) = todo.pop() {
        let part = &mut order[lo..hi];
        let count = part.len();
        if count == 1 {
            nodes[slot] = leaf(part[0]);
            continue;
        }
        let bounds = part.iter().fold(Aabb::EMPTY, |a, &b| a.union(boxes[b as usize]));
        // Best split: (cost, imbalance, axis, left count).
        let mut best = (f64::INFINITY, usize::MAX, 0usize, count / 2);
        for axis in 0..3 {
            let key = |&b: &u32| (centre(b, axis), b);
            part.sort_unstable_by(|a, b| key(a).partial_cmp(&key(b)).expect("finite boxes"));
            let mut consider = |cost: f64, left: usize| {
                let c = (cost, left.abs_diff(count - left), axis, left);
                if (c.0, c.1) < (best.0, best.1) {
                    best = c;
                }
            };
            if count <= SAH_SWEEP_MAX {
                right_areas.clear();
                let mut acc = Aabb::EMPTY;
                for &b in part.iter().rev() {
                    acc = acc.union(boxes[b as usize]);
                    right_areas.push(half_area(&acc));
                }
                let mut acc = Aabb::EMPTY;
                for left in 1..count {
                    acc = acc.union(boxes[part[left - 1] as usize]);
                    let right = right_areas[count - left - 1];
                    consider(
                        half_area(&acc) * (left - discount) as f64 + right * (count - left - discount) as f64,
                        left,
                    );
                }
            } else {
                // Bins over the centres' extent along the axis; a cut
                // between bins is a cut of the sorted order.
                let (c0, c1) = (centre(part[0], axis), centre(part[count - 1], axis));
                if c1 <= c0 {
                    continue;
                }
                let bin = |b: u32| {
                    (((centre(b, axis) - c0) / (c1 - c0) * SAH_BINS as f32) as usize).min(SAH_BINS - 1)
                };
                let mut bins = vec![(Aabb::EMPTY, 0usize); SAH_BINS];
                for &b in part.iter() {
                    let k = bin(b);
                    bins[k] = (bins[k].0.union(boxes[b as usize]), bins[k].1 + 1);
                }
                right_areas.clear();
                let mut acc = Aabb::EMPTY;
                for (a, _) in bins.iter().rev() {
                    acc = acc.union(*a);
                    right_areas.push(half_area(&acc));
                }
                let (mut acc, mut left) = (Aabb::EMPTY, 0usize);
                for k in 0..SAH_BINS - 1 {
                    acc = acc.union(bins[k].0);
                    left += bins[k].1;
                    if left == 0 || left == count {
                        continue;
                    }
                    let right = right_areas[SAH_BINS - k - 2];
                    consider(
                        half_area(&acc) * (left - discount) as f64 + right * (count - left - discount) as f64,
                        left,
                    );
                }
            }
        }
        let (_, _, axis, left) = best;
        if axis != 2 {
            let key = |&b: &u32| (centre(b, axis), b);
            part.sort_unstable_by(|a, b| key(a).partial_cmp(&key(b)).expect("finite boxes"));
        }
        nodes[slot] =
            Node { min: bounds.min.to_array(), first: next as u32, max: bounds.max.to_array(), count: 0 };
        todo.push((next + 1, lo + left, hi));
        todo.push((next, lo, lo + left));
        next += 2;
    }
    nodes
}

/// Common prefix of sorted keys i and j, extended by the indices on equal
/// codes; -1 outside the array.
fn delta(keys: &[(u64, u32)], i: usize, j: i64) -> i64 {
    if j < 0 || j >= keys.len() as i64 {
        return -1;
    }
    let (a, b) = (keys[i], keys[j as usize]);
    if a.0 != b.0 { (a.0 ^ b.0).leading_zeros() as i64 } else { 64 + (a.1 ^ b.1).leading_zeros() as i64 }
}

/// Children of internal node i: (index, is_leaf) twice (Karras, Fig. 4).
fn children(keys: &[(u64, u32)], i: usize) -> [(usize, bool); 2] {
    let ii = i as i64;
    let d: i64 = if delta(keys, i, ii + 1) - delta(keys, i, ii - 1) >= 0 { 1 } else { -1 };
    let dmin = delta(keys, i, ii - d);
    let mut lmax = 2i64;
    while delta(keys, i, ii + lmax * d) > dmin {
        lmax *= 2;
    }
    let mut l = 0i64;
    let mut t = lmax / 2;
    while t >= 1 {
        if delta(keys, i, ii + (l + t) * d) > dmin {
            l += t;
        }
        t /= 2;
    }
    let j = ii + l * d;
    let dnode = delta(keys, i, j);
    let mut s = 0i64;
    let mut t = (l + 1) / 2;
    loop {
        if delta(keys, i, ii + (s + t) * d) > dnode {
            s += t;
        }
        if t == 1 {
            break;
        }
        t = (t + 1) / 2;
    }
    let gamma = (ii + s * d + d.min(0)) as usize;
    let (lo, hi) = (ii.min(j) as usize, ii.max(j) as usize);
    [(gamma, lo == gamma), (gamma + 1, hi == gamma + 1)]
}

/// Builds the top-level tree over `boxes` (one per block, in block order).
/// Leaves have `count == 1` and `first` = block index.
pub fn build_cpu(boxes: &[Aabb]) -> Vec<Node> {
    let n = boxes.len();
    if n == 0 {
        return Vec::new();
    }
    let leaf = |b: u32| {
        let a = boxes[b as usize];
        Node { min: a.min.to_array(), first: b, max: a.max.to_array(), count: 1 }
    };
    if n == 1 {
        return vec![leaf(0)];
    }
    let q = quantizer(boxes);
    let mut keys: Vec<(u64, u32)> =
        boxes.iter().enumerate().map(|(i, b)| (q.code(b.centroid()), i as u32)).collect();
    keys.sort_unstable();
    let mut nodes = vec![Node::default(); 2 * n - 1];
    // slot_of[i]: where internal node i's own record lives.
    let mut slot_of = vec![0usize; n - 1];
    nodes[0].first = 1;
    for i in 0..n - 1 {
        for (k, (c, is_leaf)) in children(&keys, i).into_iter().enumerate() {
            let s = 2 * i + 1 + k;
            if is_leaf {
                nodes[s] = leaf(keys[c].1);
            } else {
                nodes[s] = Node { first: 2 * c as u32 + 1, ..Default::default() };
                slot_of[c] = s;
            }
        }
    }
    // Refit: every leaf's box into each ancestor (order does not matter).
    let mut acc = vec![Aabb::EMPTY; 2 * n - 1];
    for (s, node) in nodes.iter().enumerate().skip(1) {
        if node.is_leaf() {
            let b = node.aabb();
            let mut up = s;
            while up != 0 {
                let p = slot_of[(up - 1) / 2];
                acc[p] = acc[p].union(b);
                up = p;
            }
        }
    }
    for (node, b) in nodes.iter_mut().zip(acc) {
        if !node.is_leaf() {
            node.min = b.min.to_array();
            node.max = b.max.to_array();
        }
    }
    nodes
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub(crate) n: u32,
    pub(crate) _pad: [u32; 3],
    pub(crate) lo: [f32; 4],
    pub(crate) scale: [f32; 4],
    pub(crate) pre: f32,
    pub(crate) _pad2: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<Params>() == 64);

/// GPU stage: the same tree from `top.wgsl`, the GPU radix sort between.
pub fn build_gpu(ctx: &GpuContext, boxes: &[Aabb]) -> Result<Vec<Node>> {
    let n = boxes.len();
    if n <= 1 {
        return Ok(build_cpu(boxes));
    }
    let q = quantizer(boxes);
    let k = ctx.kernel(shaders::TOP)?;
    let params = ctx.uniform(
        "top",
        &Params {
            n: n as u32,
            _pad: [0; 3],
            lo: q.lo.extend(0.0).to_array(),
            scale: q.scale.extend(0.0).to_array(),
            pre: q.pre,
            _pad2: [0; 3],
        },
    )?;
    let flat: Vec<GpuBox> = boxes.iter().map(GpuBox::from).collect();
    let boxes_buf = ctx.upload("top", bytemuck::cast_slice(&flat))?;
    let keys = ctx.buffer_for::<u64>("top", n as u64)?;
    let vals = ctx.buffer_for::<u32>("top", n as u64)?;
    let nodes = ctx.buffer_for::<Node>("top", 2 * n as u64 - 1)?;
    let slots = ctx.buffer_for::<u32>("top", n as u64)?;
    // A box accumulator a node (min and max as atomic u32 encodings, each
    // a vec4) starts empty: min at the largest encoding, max at 0.
    let empty = [u32::MAX, u32::MAX, u32::MAX, u32::MAX, 0, 0, 0, 0];
    let init: Vec<[u32; 8]> = vec![empty; 2 * n - 1];
    let acc = ctx.upload("top", bytemuck::cast_slice(&init))?;
    let mut enc = ctx.encoder();
    let groups = GpuContext::groups(n as u64, 256);
    ctx.dispatch(
        &mut enc,
        &k,
        top::CODES,
        &[&params, &boxes_buf, &keys, &vals, &nodes, &slots, &acc],
        groups,
    )?;
    ctx.run("top", enc)?;
    let (keys, vals) = sort::record_sort(ctx, keys, vals, n as u64)?;
    let mut enc = ctx.encoder();
    let b = [&params, &boxes_buf, &keys, &vals, &nodes, &slots, &acc];
    ctx.dispatch(&mut enc, &k, top::RADIX, &b, GpuContext::groups(n as u64 - 1, 256))?;
    ctx.dispatch(&mut enc, &k, top::REFIT, &b, GpuContext::groups(2 * n as u64 - 1, 256))?;
    ctx.dispatch(&mut enc, &k, top::FINISH, &b, GpuContext::groups(2 * n as u64 - 1, 256))?;
    ctx.run("top", enc)?;
    ctx.read_pod("top", &nodes, 2 * n - 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    pub(crate) fn check(boxes: &[Aabb], t: &[Node]) {
        assert_eq!(t.len(), 2 * boxes.len() - 1);
        let mut seen = vec![0; boxes.len()];
        let mut stack = vec![0usize];
        while let Some(i) = stack.pop() {
            let n = t[i];
            if n.is_leaf() {
                seen[n.first as usize] += 1;
                assert_eq!(n.aabb(), boxes[n.first as usize]);
            } else {
                let c = n.first as usize;
                for k in [c, c + 1] {
                    assert!(n.aabb().contains(&t[k].aabb()));
                    stack.push(k);
                }
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
        let mut reached = vec![false; t.len()];
        let mut stack = vec![0usize];
        while let Some(i) = stack.pop() {
            assert!(!std::mem::replace(&mut reached[i], true));
            if !t[i].is_leaf() {
                stack.extend([t[i].first as usize, t[i].first as usize + 1]);
            }
        }
        assert!(reached.iter().all(|&r| r));
    }

    #[test]
    fn lbvh_covers_every_block_once() {
        let b = |x: f32, y: f32| Aabb { min: Vec3::new(x, y, 0.0), max: Vec3::new(x + 1.0, y + 1.0, 1.0) };
        for boxes in [
            vec![b(0.0, 0.0)],
            vec![b(0.0, 0.0), b(5.0, 0.0)],
            (0..100).map(|i| b((i * 37 % 101) as f32, (i % 7) as f32)).collect::<Vec<_>>(),
            // Identical centres: ties broken by block index.
            vec![b(1.0, 1.0); 33],
        ] {
            check(&boxes, &build_cpu(&boxes));
            check(&boxes, &build_sah(&boxes));
        }
    }

    #[test]
    fn sah_sweeps_and_bins_cover_every_block_once_and_beat_the_lbvh() {
        // Boxes of varied size over a slab: more than the sweep takes, so
        // the upper nodes bin.
        let boxes: Vec<Aabb> = (0..SAH_SWEEP_MAX as u32 * 3)
            .map(|i| {
                let h =
                    |k: u32| ((i.wrapping_mul(2654435761).wrapping_add(k * 40503)) % 1000) as f32 / 1000.0;
                let p = Vec3::new(h(1) * 100.0, h(2) * 10.0, h(3) * 100.0);
                Aabb { min: p, max: p + Vec3::new(h(4), h(5), h(6)) * 8.0 + 0.01 }
            })
            .collect();
        let (sah, lbvh) = (build_sah(&boxes), build_cpu(&boxes));
        check(&boxes, &sah);
        let inner = |t: &[Node]| t.iter().filter(|n| !n.is_leaf()).map(|n| half_area(&n.aabb())).sum::<f64>();
        assert!(inner(&sah) < inner(&lbvh), "SAH {} vs LBVH {}", inner(&sah), inner(&lbvh));
        assert!(build_sah(&boxes) == sah, "not deterministic");
    }
}
