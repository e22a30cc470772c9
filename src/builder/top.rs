//! Stage 6 (paper §2.4; Karras 2012): the top-level LBVH over the block
//! roots. GPU: `shaders/top.wgsl`; CPU twin below; both give the same
//! nodes, bit for bit.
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

/// Builds the top-level tree on `device`: [`build_gpu`] or [`build_cpu`].
pub fn build(device: &Device, boxes: &[Aabb]) -> Result<Vec<Node>> {
    match device {
        Device::Gpu(ctx) => build_gpu(ctx, boxes),
        Device::Cpu { .. } => Ok(build_cpu(boxes)),
    }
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
        }
    }
}
