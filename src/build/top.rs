//! Stage 6 (paper §2.4; Karras 2012): the top-level LBVH over the block
//! roots. Morton codes of the block boxes' centres (63-bit, in the
//! centres' bounds), sorted with the block index breaking ties, a binary
//! radix tree in which every internal node finds its range and split
//! independently, laid out breadth-first with adjacent children, and a
//! bottom-up refit. CPU twin; the top level has one leaf per block, so it
//! is small.

use super::bounds::Bounds;
use super::morton::Quantizer;
use crate::bvh::{Aabb, Node};

/// Builds the top-level tree over `boxes` (one per block, in block order).
/// Leaves have `count == 1` and `first` = block index.
pub fn build_cpu(boxes: &[Aabb]) -> Vec<Node> {
    let n = boxes.len();
    if n == 0 {
        return Vec::new();
    }
    let mut cb = Bounds::EMPTY;
    for b in boxes {
        cb.grow(b.centroid());
    }
    let q = Quantizer::new(&cb);
    let mut keys: Vec<(u64, u32)> = boxes.iter().enumerate().map(|(i, b)| (q.code(b.centroid()), i as u32)).collect();
    keys.sort_unstable();
    // Karras: internal node i in 0..n-1, children as (index, is_leaf).
    let delta = |i: usize, j: i64| -> i64 {
        if j < 0 || j >= n as i64 {
            return -1;
        }
        let (a, b) = (keys[i], keys[j as usize]);
        if a.0 != b.0 { (a.0 ^ b.0).leading_zeros() as i64 } else { 64 + (a.1 ^ b.1).leading_zeros() as i64 }
    };
    let mut children = vec![[(0usize, false); 2]; n.saturating_sub(1)];
    for (i, c) in children.iter_mut().enumerate() {
        let ii = i as i64;
        let d: i64 = if delta(i, ii + 1) - delta(i, ii - 1) >= 0 { 1 } else { -1 };
        let dmin = delta(i, ii - d);
        let mut lmax = 2i64;
        while delta(i, ii + lmax * d) > dmin {
            lmax *= 2;
        }
        let mut l = 0i64;
        let mut t = lmax / 2;
        while t >= 1 {
            if delta(i, ii + (l + t) * d) > dmin {
                l += t;
            }
            t /= 2;
        }
        let j = ii + l * d;
        let dnode = delta(i, j);
        let mut s = 0i64;
        let mut t = (l + 1) / 2;
        loop {
            if delta(i, ii + (s + t) * d) > dnode {
                s += t;
            }
            if t == 1 {
                break;
            }
            t = (t + 1) / 2;
        }
        let gamma = (ii + s * d + d.min(0)) as usize;
        let (lo, hi) = (ii.min(j) as usize, ii.max(j) as usize);
        *c = [(gamma, lo == gamma), (gamma + 1, hi == gamma + 1)];
    }
    // Breadth-first layout with adjacent children, then refit bottom up.
    let mut out = vec![Node::default()];
    let mut src: Vec<(usize, bool)> = vec![if n == 1 { (0, true) } else { (0, false) }];
    let mut k = 0;
    while k < src.len() {
        let (idx, leaf) = src[k];
        if leaf {
            out[k] = Node { count: 1, first: keys[idx].1, ..Default::default() };
            let b = boxes[keys[idx].1 as usize];
            out[k].min = b.min.to_array();
            out[k].max = b.max.to_array();
        } else {
            out[k].first = out.len() as u32;
            for c in children[idx] {
                src.push(c);
                out.push(Node::default());
            }
        }
        k += 1;
    }
    for k in (0..out.len()).rev() {
        if !out[k].is_leaf() {
            let c = out[k].first as usize;
            let b = out[c].aabb().union(out[c + 1].aabb());
            out[k].min = b.min.to_array();
            out[k].max = b.max.to_array();
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn check(boxes: &[Aabb]) {
        let t = build_cpu(boxes);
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
                assert!(c > i);
                for k in [c, c + 1] {
                    assert!(n.aabb().contains(&t[k].aabb()));
                    stack.push(k);
                }
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
    }

    #[test]
    fn lbvh_covers_every_block_once() {
        let b = |x: f32, y: f32| Aabb { min: Vec3::new(x, y, 0.0), max: Vec3::new(x + 1.0, y + 1.0, 1.0) };
        check(&[b(0.0, 0.0)]);
        check(&[b(0.0, 0.0), b(5.0, 0.0)]);
        check(&(0..100).map(|i| b((i * 37 % 101) as f32, (i % 7) as f32)).collect::<Vec<_>>());
        // Identical centres: ties broken by block index.
        check(&vec![b(1.0, 1.0); 33]);
    }
}
