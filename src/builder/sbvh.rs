//! Stage 5 (paper §2.3; Stich, Friedrich, Dietrich 2009): one block's SBVH,
//! the CPU twin. Binned SAH over centroid bounds (object splits, every
//! axis) and over node bounds on the node's longest axis with triangles
//! clipped to the bin planes (spatial splits, chopped boxes from the
//! actual triangle), the SBVH overlap test (a
//! spatial split is tried only when the best object split's children
//! overlap by more than α × the root's area), reference unsplitting, and a
//! duplication budget (at most `split_budget` × the block's triangles in
//! references; when it is spent, object splits only).
//!
//! The build is level-synchronous and breadth-first, as the GPU runs it
//! (`shaders/sbvh.wgsl`): every task of a level is decided against the
//! same budget state (a prefix sum in task order), partitions are stable,
//! and nodes are emitted in task order, so the output is deterministic.

use crate::bvh::{self, Aabb, BlockTriangle, Node};
use crate::device::Device;
use crate::error::{Error, Result};
use crate::gpu::shaders::{self, sbvh};
use crate::gpu::{GpuContext, bytes_of, scan};
use crate::scene::Triangle;
use bytemuck::Zeroable;
use glam::{Vec3, Vec3A};
use rayon::prelude::*;

/// Options of the per-block SBVH build.
///
/// Defaults, by measurement on the bundled dragon (202k triangles, one
/// block, CPU backend, CPU seconds of the whole build): `alpha = 1e-2`
/// gives SAH 43.00 in 0.46 s, against 42.91 in 2.14 s at Stich's 1e-5,
/// 42.93 in 0.88 s at 1e-4, 42.94 in 0.59 s at 1e-3 and 43.37 in 0.34 s
/// at 1e-1: most spatial splits deep in a block buy almost nothing.
/// `max_leaf = 4`: the SAH picks leaves itself (2 → 43.01, 4 and 8 → 42.89),
/// so the cap only bounds a leaf's work in traversal; 4 is the smallest
/// cap that costs no SAH.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SbvhOptions {
    /// Most references a leaf may hold (1..=255).
    pub max_leaf: u32,
    /// Object-split bins per axis (2..=256).
    pub bins: u32,
    /// Spatial-split bins per axis (2..=256).
    pub spatial_bins: u32,
    /// Overlap threshold α, as a fraction of the root's half area.
    pub alpha: f32,
    /// References may reach this multiple of the triangle count (≥ 1), or
    /// with a budget above 1 the triangles plus 256 when that is more (a
    /// small block of large triangles needs room to split them).
    pub split_budget: f32,
}

impl SbvhOptions {
    /// Checks the options for a build on the GPU (`gpu`, [`build_gpu`]) or
    /// the CPU: a leaf size in 1..=255 and a split budget in 1..=4 on both
    /// (the ranges a file's header is verified against), and on the GPU
    /// 2..=32 object and spatial bins (`MAXB`, the size of `sbvh.wgsl`'s
    /// workgroup bin tables). [`build_file`](super::file::build_file),
    /// [`build`] and [`build_gpu`] call it.
    pub fn check(&self, gpu: bool) -> Result<()> {
        if !(1..=255).contains(&self.max_leaf) {
            return Err(Error::InvalidOption {
                name: "leaf size",
                what: format!("{} is not in 1..=255", self.max_leaf),
            });
        }
        if !(self.split_budget >= 1.0 && self.split_budget <= 4.0) {
            return Err(Error::InvalidOption {
                name: "split budget",
                what: format!("{} is not in 1..=4", self.split_budget),
            });
        }
        if gpu && (!(2..=32).contains(&self.bins) || !(2..=32).contains(&self.spatial_bins)) {
            return Err(Error::InvalidOption {
                name: "bins",
                what: "the GPU SBVH supports 2..=32 object and spatial bins".into(),
            });
        }
        Ok(())
    }
}

impl Default for SbvhOptions {
    fn default() -> Self {
        SbvhOptions { max_leaf: 4, bins: 32, spatial_bins: 32, alpha: 1e-2, split_budget: 1.3 }
    }
}

/// A block's tree: nodes (root first) and triangles in leaf order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BlockTree {
    pub nodes: Vec<Node>,
    pub tris: Vec<BlockTriangle>,
}

#[derive(Clone, Copy, Debug)]
struct Ref {
    b: Aabb,
    tri: u32,
}

impl Ref {
    /// Filler for the reference buffers' unused slots.
    const UNUSED: Ref = Ref { b: Aabb::EMPTY, tri: u32::MAX };
}

#[derive(Clone, Copy, Debug)]
struct Task {
    node: u32,
    start: usize,
    count: usize,
    bounds: Aabb,
    /// Bounds of the references' centroids.
    centroids: Aabb,
}

#[derive(Clone, Copy, Debug)]
struct Split {
    axis: usize,
    bins: u32,
    /// Object: last bin of the left side. Spatial: the plane position.
    plane: f32,
    bin: u32,
    cost: f32,
    left: Aabb,
    right: Aabb,
    n_left: u32,
    n_right: u32,
    spatial: bool,
    /// Object: the binning's origin and scale on `axis`, for the partition.
    lo: f32,
    scale: f32,
}

/// Half areas as the SBVH compares them: of the box scaled by a power of
/// two that brings the block's largest coordinate to [1, 2). Exact, so
/// every cost compares as the unscaled one would wherever that stays in
/// range, and the f32 areas (squares of the scene's scale) neither
/// overflow for coordinates past 1e19 nor underflow below 1e-19, where
/// every cost would tie and the tree degrade to a list.
#[derive(Clone, Copy, Debug)]
struct Area(f32);

impl Area {
    fn of_block(root: &Aabb) -> Area {
        Area(crate::bvh::pow2_recip(root.min.abs().max(root.max.abs()).max_element()))
    }
    /// The scaled half area; 0 for an empty box. Each corner is scaled
    /// before the subtraction, so a box spanning f32's range has a finite
    /// extent.
    fn of(self, b: &Aabb) -> f32 {
        if b.is_empty() {
            return 0.0;
        }
        let d = b.max * self.0 - b.min * self.0;
        d.x * d.y + d.y * d.z + d.z * d.x
    }
}

/// A box in SIMD lanes (glam's `Vec3A`) for the bins and sweeps: glam
/// computes `Vec3A` and `Vec3` min, max, products and differences by the
/// same rule lane by lane (ties and NaN included), so every bit is
/// [`Aabb`]'s; one instruction where `Vec3`'s takes several.
#[derive(Clone, Copy, Debug)]
struct Box4 {
    min: Vec3A,
    max: Vec3A,
}

impl Box4 {
    const EMPTY: Box4 = Box4 { min: Vec3A::splat(f32::INFINITY), max: Vec3A::splat(f32::NEG_INFINITY) };
    fn union(self, o: Box4) -> Box4 {
        Box4 { min: self.min.min(o.min), max: self.max.max(o.max) }
    }
    fn aabb(self) -> Aabb {
        Aabb { min: self.min.into(), max: self.max.into() }
    }
}

impl From<Aabb> for Box4 {
    fn from(b: Aabb) -> Box4 {
        Box4 { min: b.min.into(), max: b.max.into() }
    }
}

impl Area {
    /// [`Area::of`] a [`Box4`], the same arithmetic.
    fn of4(self, b: &Box4) -> f32 {
        if b.min.cmpgt(b.max).any() {
            return 0.0;
        }
        let d = b.max * self.0 - b.min * self.0;
        d.x * d.y + d.y * d.z + d.z * d.x
    }
}

/// Builds the SBVH of one block on `device`: [`build_gpu`] or [`build_cpu`].
pub fn build(device: &Device, tris: &[Triangle], ids: &[u32], opt: &SbvhOptions) -> Result<BlockTree> {
    build_in(&mut Workspace::default(), device, tris, ids, opt)
}

/// The CPU build's reference buffers, kept from one block to the next by
/// a caller that builds many ([`build_in`]): fresh buffers of a block's
/// size are fresh pages, which the kernel faults in and zeroes each time.
#[derive(Debug, Default)]
pub struct Workspace {
    refs: Vec<Ref>,
    next: Vec<Ref>,
}

/// [`build`], reusing `ws`'s buffers on the CPU.
pub fn build_in(
    ws: &mut Workspace,
    device: &Device,
    tris: &[Triangle],
    ids: &[u32],
    opt: &SbvhOptions,
) -> Result<BlockTree> {
    opt.check(device.gpu().is_some())?;
    match device {
        Device::Gpu(ctx) => build_gpu(ctx, tris, ids, opt),
        Device::Cpu { .. } => Ok(build_cpu_in(ws, tris, ids, opt)),
    }
}

/// Builds the SBVH of one block on the CPU.
///
/// Each level's tasks are decided and partitioned as on the GPU, the work
/// inside a level on rayon's pool: tasks in parallel, and a big task's
/// binning split into chunks whose bins are merged (bounds by min/max and
/// counts by sums, both exact, so the merge order cannot change a bit).
/// References are partitioned into one preallocated buffer per level, at
/// offsets reserved from the split's binned counts, so no task allocates.
///
/// A task whose half area is at most the overlap threshold can never try
/// a spatial split, nor can any node below it (a child's box lies inside
/// its parent's, and the overlap tested is inside both children): its
/// subtree neither reads nor changes the duplication budget, so it is
/// taken out of the level loop and built depth first on its own, in cache,
/// with the same decisions. The tree is then laid out breadth first, the
/// order the level loop (and the GPU) emits nodes and leaves in.
pub fn build_cpu(tris: &[Triangle], ids: &[u32], opt: &SbvhOptions) -> BlockTree {
    build_cpu_in(&mut Workspace::default(), tris, ids, opt)
}

/// [`build_cpu`] in `ws`'s buffers.
fn build_cpu_in(ws: &mut Workspace, tris: &[Triangle], ids: &[u32], opt: &SbvhOptions) -> BlockTree {
    let n = tris.len();
    if n == 0 {
        return BlockTree::default();
    }
    let verts: Vec<[Vec3; 3]> = tris.iter().map(|t| [t.vertex(0), t.vertex(1), t.vertex(2)]).collect();
    let max_refs = bvh::max_refs(n, opt.split_budget);
    let (mut refs, mut next) = (std::mem::take(&mut ws.refs), std::mem::take(&mut ws.next));
    refs.clear();
    refs.extend(verts.iter().enumerate().map(|(i, v)| Ref { b: Aabb::of_points(v), tri: i as u32 }));
    let root_bounds = refs.iter().fold(Aabb::EMPTY, |a, r| a.union(r.b));
    let root_centroids = refs.iter().fold(Aabb::EMPTY, |a, r| a.grow(r.b.centroid()));
    refs.resize(max_refs, Ref::UNUSED);
    next.clear();
    next.resize(max_refs, Ref::UNUSED);
    let area = Area::of_block(&root_bounds);
    let min_overlap = opt.alpha * area.of(&root_bounds);
    let bins = opt.bins.clamp(2, 256) as usize;
    let sbins = opt.spatial_bins.clamp(2, 256) as usize;
    let ctx = Ctx { verts: &verts, area, bins, sbins, max_leaf: opt.max_leaf as usize };
    let mut total_refs = n;
    let mut shaped = vec![Shaped::new(root_bounds)];
    let mut leaf_refs: Vec<Ref> = Vec::with_capacity(n);
    let mut frozen: Vec<(Vec<Ref>, Task)> = Vec::new();
    let mut pending =
        vec![Task { node: 0, start: 0, count: n, bounds: root_bounds, centroids: root_centroids }];
    let mut level = 0;
    while !pending.is_empty() {
        // 0. Tasks past the overlap test's reach leave the loop.
        let mut active = Vec::with_capacity(pending.len());
        for t in std::mem::take(&mut pending) {
            if area.of(&t.bounds) <= min_overlap {
                shaped[t.node as usize].shape = Shape::Sub(frozen.len() as u32);
                frozen.push((refs[t.start..t.start + t.count].to_vec(), t));
            } else {
                active.push(t);
            }
        }
        let tasks = active;
        // 1. Every task finds its best object split and, when the overlap
        //    test asks for one and budget is left, its best spatial split.
        let spatial_allowed = total_refs < max_refs && level < 64;
        let found: Vec<(Option<Split>, Option<Split>)> = tasks
            .par_iter()
            .map(|t| {
                let r = &refs[t.start..t.start + t.count];
                let o = if t.count > 1 { ctx.object_split(r, &t.centroids) } else { None };
                let s = match o {
                    Some(o) if spatial_allowed && area.of(&o.left.intersection(o.right)) > min_overlap => {
                        // A side may hold every ref (the apex side of a fan
                        // of triangles sharing a vertex, whose every plane
                        // crosses them all): its box still ends at the
                        // plane, and the split's duplicates (at least one,
                        // as the other side is not empty) draw on the
                        // budget, so such splits end.
                        ctx.spatial_split(r, t.bounds).filter(|s| s.cost < o.cost)
                    }
                    _ => None,
                };
                (o, s)
            })
            .collect();
        // 2. Spatial splits draw on the duplication budget by their binned
        //    counts (an upper bound of what they add): a task's split is
        //    taken when every candidate before it in task order, taken or
        //    not, and its own still fit. A prefix sum, as on the GPU (whose
        //    frozen tasks have no candidate, so they add nothing here).
        let mut before = 0usize;
        let chosen: Vec<Option<Split>> = tasks
            .iter()
            .zip(&found)
            .map(|(t, (o, s))| match s {
                Some(s) => {
                    let dups = (s.n_left + s.n_right) as usize - t.count;
                    before += dups;
                    if total_refs + before <= max_refs { Some(*s) } else { *o }
                }
                None => *o,
            })
            .collect();
        // 3. Leaf or split; a split's references go to a region of `next`
        //    as large as its binned counts (its count for an object split
        //    or a halving), reserved in task order.
        let mut work: Vec<(&Task, Option<Split>, &mut [Ref])> = Vec::with_capacity(tasks.len());
        let mut rest: &mut [Ref] = &mut next;
        let mut offset = 0usize;
        let mut starts = Vec::with_capacity(tasks.len());
        for (t, best) in tasks.iter().zip(chosen) {
            let size = match best {
                _ if ctx.is_leaf(t, best) => 0,
                Some(s) if s.spatial => (s.n_left + s.n_right) as usize,
                _ => t.count,
            };
            let (region, tail) = std::mem::take(&mut rest).split_at_mut(size);
            rest = tail;
            starts.push(offset);
            offset += size;
            // A leaf has an empty region.
            work.push((t, best, region));
        }
        let parts: Vec<Option<Parts>> = work
            .into_par_iter()
            .map(|(t, best, out)| {
                if out.is_empty() {
                    return None;
                }
                Some(ctx.partition(&refs[t.start..t.start + t.count], best, out))
            })
            .collect();
        // 4. Shape nodes and the next level's tasks in task order.
        let mut next_tasks = Vec::with_capacity(tasks.len() * 2);
        for ((t, part), base) in tasks.iter().zip(parts).zip(starts) {
            let Some(p) = part else {
                let r = &refs[t.start..t.start + t.count];
                shaped[t.node as usize].shape = Shape::leaf(&mut leaf_refs, r);
                continue;
            };
            total_refs += p.sides[0].count + p.sides[1].count - t.count;
            let c = shaped.len() as u32;
            shaped[t.node as usize].shape = Shape::Inner { left: c };
            for (k, side) in p.sides.iter().enumerate() {
                shaped.push(Shaped::new(side.bounds));
                next_tasks.push(Task {
                    node: c + k as u32,
                    start: base + side.start,
                    count: side.count,
                    bounds: side.bounds,
                    centroids: side.centroids,
                });
            }
        }
        std::mem::swap(&mut refs, &mut next);
        pending = next_tasks;
        level += 1;
    }
    (ws.refs, ws.next) = (refs, next);
    let subs: Vec<Subtree> = frozen.into_par_iter().map(|(r, t)| ctx.subtree(r, t)).collect();
    let (nodes, leaf_refs) = lay_out(&shaped, &leaf_refs, &subs);
    let tris_out =
        leaf_refs.iter().map(|r| BlockTriangle::new(&tris[r.tri as usize], ids[r.tri as usize])).collect();
    BlockTree { nodes, tris: tris_out }
}

/// A node as the build decides it, before the breadth-first layout.
#[derive(Clone, Copy, Debug)]
struct Shaped {
    bounds: Aabb,
    shape: Shape,
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    /// References `first..first + count` of its tree's leaf store.
    Leaf { first: u32, count: u32 },
    /// Children `left` and `left + 1` of the same tree.
    Inner { left: u32 },
    /// The root of frozen subtree `.0`, built on its own.
    Sub(u32),
}

impl Shaped {
    fn new(bounds: Aabb) -> Shaped {
        Shaped { bounds, shape: Shape::Leaf { first: 0, count: 0 } }
    }
}

impl Shape {
    /// A leaf of `r`, appended to `store`.
    fn leaf(store: &mut Vec<Ref>, r: &[Ref]) -> Shape {
        let first = store.len() as u32;
        store.extend_from_slice(r);
        Shape::Leaf { first, count: r.len() as u32 }
    }
}

/// A frozen task's subtree: its nodes (root first) and leaf store.
struct Subtree {
    nodes: Vec<Shaped>,
    leaves: Vec<Ref>,
}

/// Lays the decided tree out breadth first, children in order: node
/// numbers and leaf order as the level loop emits them.
fn lay_out(shaped: &[Shaped], leaf_refs: &[Ref], subs: &[Subtree]) -> (Vec<Node>, Vec<Ref>) {
    let of = |tree: Option<u32>| match tree {
        None => (shaped, leaf_refs),
        Some(s) => (&subs[s as usize].nodes[..], &subs[s as usize].leaves[..]),
    };
    let count = shaped.len() + subs.iter().map(|s| s.nodes.len() - 1).sum::<usize>();
    let mut nodes = Vec::with_capacity(count);
    let mut leaves = Vec::with_capacity(leaf_refs.len() + subs.iter().map(|s| s.leaves.len()).sum::<usize>());
    let mut queue = std::collections::VecDeque::with_capacity(count);
    queue.push_back((None, 0u32));
    nodes.push(Node::default());
    let mut k = 0;
    while let Some((mut tree, mut i)) = queue.pop_front() {
        if let Shape::Sub(s) = of(tree).0[i as usize].shape {
            (tree, i) = (Some(s), 0);
        }
        let (src, store) = of(tree);
        let sn = src[i as usize];
        let (first, count) = match sn.shape {
            Shape::Leaf { first, count } => {
                let at = leaves.len() as u32;
                leaves.extend_from_slice(&store[first as usize..(first + count) as usize]);
                (at, count)
            }
            Shape::Inner { left } => {
                let at = nodes.len() as u32;
                nodes.push(Node::default());
                nodes.push(Node::default());
                queue.push_back((tree, left));
                queue.push_back((tree, left + 1));
                (at, 0)
            }
            // A subtree's nodes are its own.
            Shape::Sub(_) => (0, 0),
        };
        nodes[k] = Node { min: sn.bounds.min.to_array(), first, max: sn.bounds.max.to_array(), count };
        k += 1;
    }
    (nodes, leaves)
}

/// A split task's two sides: where each lies in the task's region of the
/// next level's references, and its bounds and centroid bounds.
struct Parts {
    sides: [Side; 2],
}

#[derive(Clone, Copy)]
struct Side {
    start: usize,
    count: usize,
    bounds: Aabb,
    centroids: Aabb,
}

impl Side {
    /// The side of `refs[start..start + count]`.
    fn of(refs: &[Ref], start: usize, count: usize) -> Side {
        let (mut bounds, mut centroids) = (Aabb::EMPTY, Aabb::EMPTY);
        for r in &refs[start..start + count] {
            bounds = bounds.union(r.b);
            centroids = centroids.grow(r.b.centroid());
        }
        Side { start, count, bounds, centroids }
    }
}

/// References a binning pass takes in one piece; bigger tasks are binned in
/// chunks of this many on rayon's pool.
const BIN_CHUNK: usize = 8192;

/// What every task of a block shares.
struct Ctx<'a> {
    verts: &'a [[Vec3; 3]],
    area: Area,
    bins: usize,
    sbins: usize,
    max_leaf: usize,
}

/// Bins of the three axes, `bins` entries per axis: bounds, references
/// entering and leaving each (object bins count in `enter` only), and a
/// bit per touched bin, so resetting and sweeping cost what a task
/// touched, not the bin count.
#[derive(Default)]
struct Bins {
    bins: usize,
    b: Vec<Box4>,
    enter: Vec<u32>,
    exit: Vec<u32>,
    touched: Vec<u64>,
}

impl Bins {
    fn new(bins: usize) -> Bins {
        let n = 3 * bins;
        Bins {
            bins,
            b: vec![Box4::EMPTY; n],
            enter: vec![0; n],
            exit: vec![0; n],
            touched: vec![0; n.div_ceil(64)],
        }
    }
    /// Empties the touched bins (all of them when `bins` changed).
    fn reset(&mut self, bins: usize) {
        if self.bins != bins {
            *self = Bins::new(bins);
            return;
        }
        for w in 0..self.touched.len() {
            let mut m = std::mem::take(&mut self.touched[w]);
            while m != 0 {
                let k = w * 64 + m.trailing_zeros() as usize;
                m &= m - 1;
                self.b[k] = Box4::EMPTY;
                self.enter[k] = 0;
                self.exit[k] = 0;
            }
        }
    }
    fn touch(&mut self, k: usize) {
        self.touched[k / 64] |= 1 << (k % 64);
    }
    fn grow(&mut self, k: usize, b: Aabb) {
        self.grow4(k, b.into());
    }
    fn grow4(&mut self, k: usize, b: Box4) {
        self.b[k] = self.b[k].union(b);
        self.touch(k);
    }
    fn merge(mut self, o: Bins) -> Bins {
        for (a, b) in self.b.iter_mut().zip(&o.b) {
            *a = a.union(*b);
        }
        for (a, b) in self.enter.iter_mut().zip(&o.enter) {
            *a += b;
        }
        for (a, b) in self.exit.iter_mut().zip(&o.exit) {
            *a += b;
        }
        for (a, b) in self.touched.iter_mut().zip(&o.touched) {
            *a |= b;
        }
        self
    }
    /// The touched bins of `axis`, ascending, as indices within the axis.
    fn touched_of(&self, axis: usize, out: &mut Vec<usize>) {
        out.clear();
        let (lo, hi) = (axis * self.bins, (axis + 1) * self.bins);
        for w in lo / 64..hi.div_ceil(64) {
            let mut m = self.touched[w];
            while m != 0 {
                let k = w * 64 + m.trailing_zeros() as usize;
                m &= m - 1;
                if (lo..hi).contains(&k) {
                    out.push(k - lo);
                }
            }
        }
    }
}

/// Fills `bins` over `r`: in one piece for a small task (`reset` clears
/// the reused bins), else in chunks on rayon's pool, merged.
fn bin_into<B: Send>(
    r: &[Ref],
    bins: &mut B,
    reset: impl Fn(&mut B),
    new: impl Fn() -> B + Sync,
    fill: impl Fn(&[Ref], &mut B) + Sync,
    merge: impl Fn(B, B) -> B + Sync + Send,
) {
    if r.len() < 2 * BIN_CHUNK {
        reset(bins);
        fill(r, bins);
        return;
    }
    *bins = r
        .par_chunks(BIN_CHUNK)
        .map(|c| {
            let mut b = new();
            fill(c, &mut b);
            b
        })
        .reduce_with(merge)
        .unwrap_or_else(new);
}

/// Bins and sweep state a worker reuses from task to task.
#[derive(Default)]
struct Scratch {
    object: Bins,
    spatial: Bins,
    touched: Vec<usize>,
    right: Vec<(usize, Box4, u32)>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Runs `f` with this thread's scratch, taken out for the call (a nested
/// call, from work rayon runs while `f` waits, gets a fresh one).
fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    let mut s = SCRATCH.with(|c| c.take());
    let r = f(&mut s);
    SCRATCH.with(|c| c.replace(s));
    r
}

/// [`object_bin`] of three products `(c - lo) * scale` at once, each at
/// most `last` (`bins - 1` in every lane): clamped to `0..=last` first (a
/// negative or NaN product to 0, as the cast does), then truncated, which
/// is the cast's result clamped, bit for bit; one SIMD conversion instead
/// of three saturating casts.
fn object_bins3(f: Vec3A, last: Vec3A) -> [u32; 3] {
    // `max` with NaN in the first operand yields the second (0).
    let c = f.max(Vec3A::ZERO).min(last);
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{__m128i, _mm_cvttps_epi32, _mm_set_ps};
        // SAFETY: SSE2 is part of every x86_64 target's baseline. The
        // vector is built by value, whatever backend glam was built with.
        let i: __m128i = unsafe { _mm_cvttps_epi32(_mm_set_ps(0.0, c.z, c.y, c.x)) };
        let a: [i32; 4] = bytemuck::cast(i);
        [a[0] as u32, a[1] as u32, a[2] as u32]
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        [c.x as u32, c.y as u32, c.z as u32]
    }
}

/// Where object binning puts a centroid coordinate: the bin of
/// `(c - lo) * scale`, truncated (negative and NaN to 0), at most `last`.
pub(super) fn object_bin(c: f32, lo: f32, scale: f32, last: usize) -> usize {
    (((c - lo) * scale) as usize).min(last)
}

/// The planes of spatial bins on one axis: `lo + ext * (k / bins)` for
/// k in 1..bins, with a multiplier that guesses a coordinate's bin.
struct Planes {
    /// The first `len` are the planes; no allocation a task.
    all: [f32; 255],
    len: usize,
    lo: f32,
    inv: f32,
}

impl Planes {
    /// No planes: an axis that is not binned.
    const NONE: Planes = Planes { all: [0.0; 255], len: 0, lo: 0.0, inv: 0.0 };
    fn new(b: Aabb, axis: usize, bins: usize) -> Planes {
        let (lo, ext) = (b.min[axis], b.max[axis] - b.min[axis]);
        let mut all = [0.0; 255];
        for k in 1..bins {
            all[k - 1] = lo + ext * (k as f32 / bins as f32);
        }
        Planes { all, len: bins - 1, lo, inv: bins as f32 / ext }
    }
    fn p(&self) -> &[f32] {
        &self.all[..self.len]
    }
    /// Planes at or below `x` (`le`) or below it: a guess from the bin
    /// width, corrected against the planes themselves, so the count is the
    /// binary search's exactly (the planes are non-decreasing).
    fn count(&self, x: f32, le: bool) -> usize {
        let p = self.p();
        let below = |q: f32| if le { q <= x } else { q < x };
        let mut k = (((x - self.lo) * self.inv) as usize).min(p.len());
        while k > 0 && !below(p[k - 1]) {
            k -= 1;
        }
        while k < p.len() && below(p[k]) {
            k += 1;
        }
        k
    }
    /// Bin of a ref's min (planes at or below it) and max (planes below it).
    fn range(&self, lo: f32, hi: f32) -> (usize, usize) {
        let first = self.count(lo, true);
        (first, self.count(hi, false).max(first))
    }
}

impl Ctx<'_> {
    /// Whether task `t` becomes a leaf given its best split.
    fn is_leaf(&self, t: &Task, best: Option<Split>) -> bool {
        let a = self.area.of(&t.bounds);
        match best {
            None => t.count <= self.max_leaf || t.count == 1,
            Some(s) => t.count <= self.max_leaf && a * t.count as f32 <= a + s.cost,
        }
    }

    /// The subtree of frozen task `root` over its references `refs`, depth
    /// first: object splits only (see [`build_cpu`]), each partition
    /// through a scratch buffer and back, so it stays stable.
    fn subtree(&self, refs: Vec<Ref>, root: Task) -> Subtree {
        let n = refs.len();
        let mut nodes = vec![Shaped::new(root.bounds)];
        let mut leaves = Vec::with_capacity(n);
        // A task's refs lie in buffer `depth % 2` and its children's, at the
        // same offsets, in the other: a partition is stable without a copy
        // back.
        let mut bufs = [refs, vec![Ref::UNUSED; n]];
        let mut stack = vec![(Task { node: 0, start: 0, ..root }, 0usize)];
        while let Some((t, b)) = stack.pop() {
            let [a, z] = &mut bufs;
            let (src, dst) = if b == 0 { (a, z) } else { (z, a) };
            let r = &src[t.start..t.start + t.count];
            let best = if t.count > 1 { self.object_split(r, &t.centroids) } else { None };
            if self.is_leaf(&t, best) {
                nodes[t.node as usize].shape = Shape::leaf(&mut leaves, r);
                continue;
            }
            let p = self.partition(r, best, &mut dst[t.start..t.start + t.count]);
            let c = nodes.len() as u32;
            nodes[t.node as usize].shape = Shape::Inner { left: c };
            for (k, side) in p.sides.iter().enumerate() {
                nodes.push(Shaped::new(side.bounds));
                let child = Task {
                    node: c + k as u32,
                    start: t.start + side.start,
                    count: side.count,
                    bounds: side.bounds,
                    centroids: side.centroids,
                };
                stack.push((child, 1 - b));
            }
        }
        Subtree { nodes, leaves }
    }

    /// Best binned SAH object split over the refs' centroid bounds `cb`, if
    /// any axis has extent.
    fn object_split(&self, r: &[Ref], cb: &Aabb) -> Option<Split> {
        let bins = self.bins;
        // One pass bins all three axes; an axis without extent (or NaN) is
        // skipped.
        let ext = cb.max - cb.min;
        let live: [bool; 3] =
            std::array::from_fn(|a| ext[a].partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater));
        if !live.iter().any(|&l| l) {
            return None;
        }
        let scale: [f32; 3] = std::array::from_fn(|a| if live[a] { bins as f32 / ext[a] } else { 0.0 });
        let (lo4, scale4) = (Vec3A::from(cb.min), Vec3A::from_array(scale));
        let last = Vec3A::splat((bins - 1) as f32);
        let fill = |chunk: &[Ref], out: &mut Bins| {
            for x in chunk {
                let b = Box4::from(x.b);
                // `Aabb::centroid` and `object_bin`'s product, lane by lane
                // (the same IEEE operations, so the same bits).
                let k3 = object_bins3(((b.min + b.max) * 0.5 - lo4) * scale4, last);
                for axis in (0..3).filter(|&a| live[a]) {
                    let k = axis * bins + k3[axis] as usize;
                    out.grow4(k, b);
                    out.enter[k] += 1;
                }
            }
        };
        with_scratch(|sc| {
            let ob = &mut sc.object;
            bin_into(r, ob, |b| b.reset(bins), || Bins::new(bins), fill, Bins::merge);
            let mut best: Option<Split> = None;
            for axis in (0..3).filter(|&a| live[a]) {
                let s = axis * bins..(axis + 1) * bins;
                let n = &ob.enter[s.clone()];
                ob.touched_of(axis, &mut sc.touched);
                sweep(
                    &ob.b[s],
                    n,
                    n,
                    &sc.touched,
                    self.area,
                    &mut sc.right,
                    |i, left, right, nl, nr, cost| {
                        if best.is_none_or(|b| cost < b.cost) {
                            best = Some(Split {
                                axis,
                                bins: bins as u32,
                                plane: 0.0,
                                bin: i as u32,
                                cost,
                                left: left.aabb(),
                                right: right.aabb(),
                                n_left: nl,
                                n_right: nr,
                                spatial: false,
                                lo: cb.min[axis],
                                scale: scale[axis],
                            });
                        }
                    },
                );
            }
            best
        })
    }

    /// Best binned spatial split over the node bounds `nb`.
    fn spatial_split(&self, r: &[Ref], nb: Aabb) -> Option<Split> {
        let bins = self.sbins;
        // Only the node's longest axis (the first of equals), if it has
        // extent: on the bench's scans and building, a third of the
        // spatial binning's work for SAH within 0.3% (dragon x5 at 64 MiB
        // 25.069 -> 25.154; architecture 64.690 -> 64.629 at 64 MiB and
        // 71.306 -> 71.294 at 4 MiB).
        let e = nb.max - nb.min;
        let longest = (0..3).find(|&a| e[a] == e.max_element()).unwrap_or(0);
        let live: [bool; 3] = std::array::from_fn(|a| {
            a == longest && e[a].partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater)
        });
        if !live.iter().any(|&l| l) {
            return None;
        }
        let planes: [Planes; 3] =
            std::array::from_fn(|a| if live[a] { Planes::new(nb, a, bins) } else { Planes::NONE });
        let fill = |chunk: &[Ref], out: &mut Bins| {
            for x in chunk {
                let v = &self.verts[x.tri as usize];
                for axis in (0..3).filter(|&a| live[a]) {
                    let p = &planes[axis];
                    let (first, last) = p.range(x.b.min[axis], x.b.max[axis]);
                    let base = axis * bins;
                    out.enter[base + first] += 1;
                    out.exit[base + last] += 1;
                    // Clipped only across the planes the ref spans: a ref
                    // inside one bin is one bin update.
                    let mut rest = x.b;
                    for k in first..last {
                        let (l, rr) = split_box(v, rest, axis, p.p()[k]);
                        out.grow(base + k, l);
                        rest = rr;
                    }
                    out.grow(base + last, rest);
                }
            }
        };
        with_scratch(|sc| {
            let sb = &mut sc.spatial;
            bin_into(r, sb, |b| b.reset(bins), || Bins::new(bins), fill, Bins::merge);
            let mut best: Option<Split> = None;
            for axis in (0..3).filter(|&a| live[a]) {
                let s = axis * bins..(axis + 1) * bins;
                let p = planes[axis].p();
                let right = &mut sc.right;
                sb.touched_of(axis, &mut sc.touched);
                let t = &sc.touched;
                sweep(
                    &sb.b[s.clone()],
                    &sb.enter[s.clone()],
                    &sb.exit[s],
                    t,
                    self.area,
                    right,
                    |i, left, right, nl, nr, cost| {
                        if best.is_none_or(|b| cost < b.cost) {
                            best = Some(Split {
                                axis,
                                bins: bins as u32,
                                plane: p[i],
                                bin: i as u32,
                                cost,
                                left: left.aabb(),
                                right: right.aabb(),
                                n_left: nl,
                                n_right: nr,
                                spatial: true,
                                lo: 0.0,
                                scale: 0.0,
                            });
                        }
                    },
                );
            }
            best
        })
    }

    /// Partitions a task's refs `r` by `best` into `out`, its region of
    /// the next level: stable, left then right.
    fn partition(&self, r: &[Ref], best: Option<Split>, out: &mut [Ref]) -> Parts {
        let parts = match best {
            Some(s) if s.spatial => {
                let p = self.partition_spatial(r, &s, out);
                let [l, rr] = p.sides;
                // An empty side (every straddler of a side kept whole on
                // the other, or clipped away) would not make progress:
                // halved in order, as the GPU's `finalize` does. A side of
                // every ref does make progress (see the candidates above).
                if l.count == 0 || rr.count == 0 { halve(r, out) } else { p }
            }
            Some(s) => partition_object(r, &s, out),
            // No usable split (identical centroids, over the leaf size):
            // halve in order, which always makes progress.
            None => halve(r, out),
        };
        if parts.sides.iter().any(|s| s.count == 0) { halve(r, out) } else { parts }
    }

    /// Spatial partition: refs wholly on one side go there; a straddling
    /// ref goes wholly to one side when that is cheaper than duplicating it
    /// (reference unsplitting, judged against the split's own boxes and
    /// counts so that every ref decides independently), else it is clipped
    /// into both. Left refs from `out[0]`, right ones from
    /// `out[s.n_left]`: the binned counts bound each side.
    fn partition_spatial(&self, r: &[Ref], s: &Split, out: &mut [Ref]) -> Parts {
        let (a, p) = (s.axis, s.plane);
        let area = self.area;
        let (al, ar) = (area.of(&s.left), area.of(&s.right));
        let (nl, nr) = (s.n_left as f32, s.n_right as f32);
        let dup_cost = al * nl + ar * nr;
        let right_start = s.n_left as usize;
        let (left, right) = out.split_at_mut(right_start);
        let mut sides = [Sink::new(left, 0), Sink::new(right, right_start)];
        for x in r {
            if x.b.max[a] <= p && x.b.min[a] < p {
                sides[0].push(*x);
            } else if x.b.min[a] >= p {
                sides[1].push(*x);
            } else {
                let all_left = area.of(&s.left.union(x.b)) * nl + ar * (nr - 1.0);
                let all_right = al * (nl - 1.0) + area.of(&s.right.union(x.b)) * nr;
                if all_left < dup_cost && all_left <= all_right {
                    sides[0].push(*x);
                } else if all_right < dup_cost {
                    sides[1].push(*x);
                } else {
                    let (lb, rb) = split_box(&self.verts[x.tri as usize], x.b, a, p);
                    if !lb.is_empty() {
                        sides[0].push(Ref { b: lb, tri: x.tri });
                    }
                    if !rb.is_empty() {
                        sides[1].push(Ref { b: rb, tri: x.tri });
                    }
                }
            }
        }
        Parts { sides: sides.map(|s| s.side()) }
    }
}

/// Writes refs into a slice, tracking the side's bounds and centroids.
struct Sink<'a> {
    out: &'a mut [Ref],
    start: usize,
    count: usize,
    bounds: Box4,
    centroids: Box4,
}

impl<'a> Sink<'a> {
    fn new(out: &'a mut [Ref], start: usize) -> Sink<'a> {
        Sink { out, start, count: 0, bounds: Box4::EMPTY, centroids: Box4::EMPTY }
    }
    fn push(&mut self, r: Ref) {
        let b = Box4::from(r.b);
        self.bounds = self.bounds.union(b);
        self.push_centroid(r, (b.min + b.max) * 0.5);
    }
    /// [`push`](Self::push) for a ref whose side's bounds are known: only
    /// its centroid `c` is gathered.
    fn push_centroid(&mut self, r: Ref, c: Vec3A) {
        self.out[self.count] = r;
        self.count += 1;
        self.centroids = self.centroids.union(Box4 { min: c, max: c });
    }
    fn side(self) -> Side {
        let (bounds, centroids) = (self.bounds.aabb(), self.centroids.aabb());
        Side { start: self.start, count: self.count, bounds, centroids }
    }
}

/// Object partition by `s`'s bins (the same bins as `object_split`,
/// recomputed exactly): left refs first, then right ones.
fn partition_object(r: &[Ref], s: &Split, out: &mut [Ref]) -> Parts {
    let last = Vec3A::splat((s.bins - 1) as f32);
    let (lo, scale) = (Vec3A::splat(s.lo), Vec3A::splat(s.scale));
    let (left, right) = out[..r.len()].split_at_mut(s.n_left as usize);
    let mut sides = [Sink::new(left, 0), Sink::new(right, s.n_left as usize)];
    for x in r {
        // `Aabb::centroid` lane by lane, and `object_bin` of the split
        // axis's lane.
        let b = Box4::from(x.b);
        let c = (b.min + b.max) * 0.5;
        let k = object_bins3((c - lo) * scale, last)[s.axis];
        sides[(k > s.bin) as usize].push_centroid(*x, c);
    }
    // The split's side boxes are the unions of these refs' boxes (the same
    // bins, merged exactly).
    let [mut l, mut rr] = sides.map(|s| s.side());
    (l.bounds, rr.bounds) = (s.left, s.right);
    Parts { sides: [l, rr] }
}

/// The refs in order, cut in half.
fn halve(r: &[Ref], out: &mut [Ref]) -> Parts {
    out[..r.len()].copy_from_slice(r);
    let h = r.len() / 2;
    Parts { sides: [Side::of(out, 0, h), Side::of(out, h, r.len() - h)] }
}

/// Sweeps bin bounds and counts; calls `f(last left bin, L, R, NL, NR, cost)`
/// for each plane with both sides non-empty. `enter` counts refs starting
/// in a bin, `exit` refs ending in it (equal for object bins).
///
/// Only planes after a `touched` bin (ascending) are costed: past an
/// untouched bin both sides, and so the cost, are the previous plane's,
/// and a split is taken only at a strictly lower cost, so the first of
/// equal planes is the one reported either way. A small task sweeps its
/// few touched bins, not all of them.
fn sweep(
    bb: &[Box4],
    enter: &[u32],
    exit: &[u32],
    touched: &[usize],
    area: Area,
    right: &mut Vec<(usize, Box4, u32)>,
    mut f: impl FnMut(usize, Box4, Box4, u32, u32, f32),
) {
    // Touched bins, last first, each with the union and exits of it and
    // every touched bin after it.
    right.clear();
    let (mut acc, mut cnt) = (Box4::EMPTY, 0u32);
    for &i in touched.iter().rev() {
        acc = acc.union(bb[i]);
        cnt += exit[i];
        right.push((i, acc, cnt));
    }
    let (mut acc, mut cnt) = (Box4::EMPTY, 0u32);
    for w in (1..right.len()).rev() {
        let i = right[w].0;
        acc = acc.union(bb[i]);
        cnt += enter[i];
        let (_, rb, nr) = right[w - 1];
        if cnt == 0 || nr == 0 {
            continue;
        }
        let cost = area.of4(&acc) * cnt as f32 + area.of4(&rb) * nr as f32;
        f(i, acc, rb, cnt, nr, cost);
    }
}

/// Relative widening of a clipped crossing point, 2^-20 (see [`split_box`]).
const CLIP_PAD: f32 = 1.0 / 1_048_576.0;

/// The parts of triangle `v` (clipped to box `b`) on either side of the
/// plane at `p` on `axis`: boxes that contain the exact parts.
fn split_box(v: &[Vec3; 3], b: Aabb, axis: usize, p: f32) -> (Aabb, Aabb) {
    let (mut l, mut r) = (Aabb::EMPTY, Aabb::EMPTY);
    for e in 0..3 {
        let (u, w) = (v[e], v[(e + 1) % 3]);
        let (cu, cw) = (u[axis], w[axis]);
        if cu <= p {
            l = l.grow(u);
        }
        if cu >= p {
            r = r.grow(u);
        }
        if (cu < p && cw > p) || (cu > p && cw < p) {
            let mut x = u + (w - u) * ((p - cu) / (cw - cu));
            x[axis] = p;
            // The crossing carries a few roundings (at most 11 units of
            // 2^-24 of |u| + |w|, with a GPU's 2.5-ulp division): widen it
            // by more on the other axes so the clipped boxes cover the
            // exact part of the triangle (clamped to `b` below). Without
            // this a ray through the triangle near the plane can miss both
            // parts' boxes.
            let e = (u.abs() + w.abs()) * CLIP_PAD;
            let (mut xl, mut xh) = (x - e, x + e);
            xl[axis] = p;
            xh[axis] = p;
            // `xl <= xh` lane by lane (or NaN in both, or NaN in one where
            // the other is infinite, which the NaN-ignoring min and max
            // skip alike), so growing by both moves the minimum only by
            // `xl` and the maximum only by `xh`: the same box in half the
            // work.
            l = Aabb { min: l.min.min(xl), max: l.max.max(xh) };
            r = Aabb { min: r.min.min(xl), max: r.max.max(xh) };
        }
    }
    let mut l = l.intersection(b);
    let mut r = r.intersection(b);
    l.max[axis] = l.max[axis].min(p);
    r.min[axis] = r.min[axis].max(p);
    (l, r)
}

/// Bytes of the level loop's allocations ([`loop_bytes`]) that do not grow
/// with the block: the loop's state, the parameters and each scan level's
/// parameters and rounding, under 2 KiB; the scans' block sums grow with
/// it and are charged [`SCAN_BYTES_PER_TRIANGLE`] a triangle.
const SCRATCH_BYTES: u64 = 4096;
/// Bytes a triangle is charged for the scans' scratch in the blocking's
/// linear working set ([`gpu_bytes_per_triangle`]); the scratch is about
/// 1/1024 of the scanned bytes (some 30 B a triangle), so this covers it at
/// any block size.
const SCAN_BYTES_PER_TRIANGLE: u64 = 4;

/// Tasks of more references than this are decided a workgroup per chunk
/// of this many references, their bins merged (`CHUNK` in `sbvh.wgsl`).
///
/// The chunks' partial records (`PART_WORDS` = 780 words each) follow the
/// level's totals in the counts buffer, and always fit its `4 (r + 1)`
/// words: with `b` big tasks of `S` references in all, the level has
/// fewer than `2 S / 1024` chunks (each task's `⌈c / 1024⌉ < 2c / 1024`)
/// and at most `n_refs − S + b` tasks (each holds a reference), so the
/// sections' `4 (n_tasks + 1)` words plus `780 × 2 S / 1024 ≈ 1.52 S`
/// stay under `4 (n_refs + 1) ≤ 4 (r + 1)`.
///
/// It also bounds the loop iterations of one invocation, which lavapipe
/// caps (see `sbvh.wgsl`). The shader's constant, which `advance` uses
/// (pinned by a test here).
#[cfg_attr(not(test), allow(dead_code))]
const BIG_TASK_REFS: u64 = 1024;

/// Tasks of at most this many references are decided one invocation each
/// (`decide_small`, `SMALL` in `sbvh.wgsl`), bigger ones up to
/// [`BIG_TASK_REFS`] a workgroup each (`decide`). The shader's constant
/// (pinned by a test here).
#[cfg_attr(not(test), allow(dead_code))]
const SMALL_TASK_REFS: u64 = 256;

/// Sections of the counts buffer (`tcount` in `sbvh.wgsl`) before the
/// level's totals: per task duplicates, references out, leaf references and
/// splits, each `n_tasks + 1` words (a task's count, then the scanned total).
const COUNT_SECTIONS: u64 = 4;

/// Word offset of counts section `k` (0 duplicates, 1 references out,
/// 2 leaf references, 3 splits) at a level of `n_tasks` tasks, after the
/// loop's state ([`GpuCtrl`], [`CTRL_WORDS`]). The same layout as
/// `count_at` in `sbvh.wgsl`, which writes and reads it.
const fn count_section(k: u64, n_tasks: u64) -> u64 {
    CTRL_WORDS.saturating_add(k.saturating_mul(n_tasks.saturating_add(1)))
}

/// Words of the loop's state at the start of the counts buffer
/// (`CTRL_WORDS` in `sbvh.wgsl`).
const CTRL_WORDS: u64 = (size_of::<GpuCtrl>() / 4) as u64;

/// Byte offset of the level's [`LevelTotals`] in the counts buffer, after
/// its [`COUNT_SECTIONS`] sections: `totals_at` in `sbvh.wgsl`.
const fn totals_offset(n_tasks: u64) -> u64 {
    bytes_of::<u32>(count_section(COUNT_SECTIONS, n_tasks))
}

/// The totals' slot: a [`LevelTotals`] padded to four words, the room the
/// budget figures (and so the blocking) have always counted for it.
const TOTALS_SLOT_BYTES: u64 = bytes_of::<[u32; 4]>(1);
const _: () = assert!(std::mem::size_of::<LevelTotals>() as u64 <= TOTALS_SLOT_BYTES);

/// The buffers [`build_gpu`] allocates for `n` triangles with room for `r`
/// references: the one declaration behind its allocations, [`gpu_bytes`]
/// and the blocking's working set ([`super::blocks::WorkingSet`]).
#[derive(Clone, Copy, Debug)]
struct GpuBuffers {
    /// The triangles in leaf-row layout.
    tris: u64,
    /// References, double-buffered by level.
    refs: u64,
    /// Tasks, double-buffered by level (at most one task per reference).
    tasks: u64,
    /// One decision per task: the largest buffer, which must fit one binding.
    decisions: u64,
    /// Two side flags per reference and a total, for the partition's scan;
    /// before it, `plan`'s two sections of a word per task and a total.
    flags: u64,
    /// The level loop's state ([`GpuCtrl`]), then four counts per task and
    /// a total each, for the per-task scans, and the level's
    /// [`LevelTotals`].
    counts: u64,
    /// The references of finished leaves.
    leaf_refs: u64,
    /// Nodes, at most two per reference.
    nodes: u64,
}

impl GpuBuffers {
    const fn new(n: u64, r: u64) -> GpuBuffers {
        GpuBuffers {
            tris: bytes_of::<BlockTriangle>(n),
            refs: bytes_of::<GpuRef>(2 * r),
            tasks: bytes_of::<GpuTask>(2 * r),
            decisions: bytes_of::<GpuDecision>(r),
            flags: bytes_of::<[u32; 2]>(r + 1),
            counts: totals_offset(r).saturating_add(TOTALS_SLOT_BYTES),
            leaf_refs: bytes_of::<GpuRef>(r),
            nodes: bytes_of::<Node>(2 * r),
        }
    }
    /// All the buffers' bytes; saturating like [`bytes_of`], so a block too
    /// large to count is `u64::MAX`, over any budget.
    const fn total(&self) -> u64 {
        self.tris
            .saturating_add(self.refs)
            .saturating_add(self.tasks)
            .saturating_add(self.decisions)
            .saturating_add(self.flags)
            .saturating_add(self.counts)
            .saturating_add(self.leaf_refs)
            .saturating_add(self.nodes)
    }
}

/// GPU bytes [`build_gpu`] allocates for a block of `n` triangles, beside
/// the read-back staging buffer: its buffers and the level loop's (the
/// scans' scratch, the copy of the loop's state the dispatches read their
/// counts from, the parameters). At most [`GPU_FIXED_BYTES`] plus
/// [`gpu_bytes_per_triangle`] a triangle.
pub fn gpu_bytes(n: u64, opt: &SbvhOptions) -> u64 {
    let r = bvh::max_refs(n as usize, opt.split_budget) as u64;
    GpuBuffers::new(n, r).total().saturating_add(loop_bytes(r))
}

/// Bytes of the level loop's own allocations for `r` references: the four
/// scans' scratch ([`scan::IndirectScan`] over their sections' largest
/// lengths), the counts' copy of [`GpuCtrl`] and the [`GpuParams`]
/// uniform (16-byte rounded, as uniforms and control buffers are).
fn loop_bytes(r: u64) -> u64 {
    let scans = scan_capacities(r).map(scan::scratch_bytes).iter().sum::<u64>();
    scans
        + (size_of::<GpuCtrl>() as u64).next_multiple_of(16)
        + (size_of::<GpuParams>() as u64).next_multiple_of(16)
}

/// The largest length of each scan of a level for `r` references, by
/// `SCAN_*` slot (see `set_scan` in sbvh.wgsl): plan's 2 (t + 1) and
/// mark's 2 (refs + 1) flags, the duplicates' t + 1 and the task counts'
/// 3 (t + 1) words, with t ≤ r tasks.
fn scan_capacities(r: u64) -> [u64; 4] {
    [2 * (r + 1), r + 1, 2 * (r + 1), count_section(COUNT_SECTIONS, r) - count_section(1, r)]
}

/// The part of [`gpu_bytes`] that does not grow with the block: with the
/// scratch, room for the [`bvh::MIN_SPLIT_REFS`] duplicates any block may
/// hold (a small block holds more references than its split budget's
/// multiple, never more than that many more).
pub(crate) const GPU_FIXED_BYTES: u64 =
    GpuBuffers::new(0, bvh::MIN_SPLIT_REFS as u64).total() + SCRATCH_BYTES;

/// GPU bytes a triangle costs [`build_gpu`] at `opt`'s split budget, for
/// the blocking's linear working set: its leaf row, `split_budget`
/// references' worth of every per-reference buffer (rounded up), and
/// 4 B for the scans' scratch. 520 at the default split budget of 1.3.
pub fn gpu_bytes_per_triangle(opt: &SbvhOptions) -> u64 {
    let none = GpuBuffers::new(0, 0).total();
    let per_triangle = GpuBuffers::new(1, 0).total() - none;
    let per_reference = GpuBuffers::new(0, 1).total() - none;
    let references = (per_reference as f64 * opt.split_budget.max(1.0) as f64).ceil() as u64;
    per_triangle + references + SCAN_BYTES_PER_TRIANGLE
}

/// Most triangles a block may have for [`build_gpu`]'s largest buffer (the
/// decisions, one per possible task) to fit a `binding`-byte binding; 0
/// when not even one does.
pub fn max_block_triangles(binding: u64, opt: &SbvhOptions) -> u64 {
    let decision = size_of::<GpuDecision>() as f64;
    let mut n = (binding as f64 / (decision * opt.split_budget.max(1.0) as f64)) as u64;
    // 0 when not even one triangle fits (a block of one holds 256
    // duplicates' decisions under a split budget above 1).
    while n > 0 && GpuBuffers::new(0, bvh::max_refs(n as usize, opt.split_budget) as u64).decisions > binding
    {
        n -= 1;
    }
    n
}

/// A task's decision as `sbvh.wgsl` stores it (written by `decide` and
/// `choose`, read by `mark` and `finalize`; the host only sizes it). `mode`:
/// 0 leaf, 1 object, 2 spatial, 3 halve. `o_*`: the best object split,
/// `s_*`: the best spatial split, `nl`/`nr`: the chosen split's sides.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GpuDecision {
    pub(crate) bmin: [f32; 3],
    pub(crate) mode: u32,
    pub(crate) bmax: [f32; 3],
    pub(crate) count: u32,
    pub(crate) cmin: [f32; 3],
    pub(crate) o_axis: u32,
    pub(crate) o_scale: f32,
    pub(crate) o_bin: u32,
    pub(crate) o_cost: f32,
    pub(crate) o_valid: u32,
    pub(crate) s_lmin: [f32; 3],
    pub(crate) s_axis: u32,
    pub(crate) s_lmax: [f32; 3],
    pub(crate) s_valid: u32,
    pub(crate) s_rmin: [f32; 3],
    pub(crate) s_nl: u32,
    pub(crate) s_rmax: [f32; 3],
    pub(crate) s_nr: u32,
    pub(crate) s_plane: f32,
    pub(crate) s_cost: f32,
    pub(crate) nl: u32,
    pub(crate) nr: u32,
}
const _: () = assert!(std::mem::size_of::<GpuDecision>() == 144);

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GpuParams {
    pub(crate) n_tasks: u32,
    pub(crate) n_refs: u32,
    pub(crate) ref_in: u32,
    pub(crate) ref_out: u32,
    pub(crate) task_in: u32,
    pub(crate) task_out: u32,
    pub(crate) leaf_base: u32,
    pub(crate) node_base: u32,
    pub(crate) total_refs: u32,
    pub(crate) max_refs: u32,
    pub(crate) max_leaf: u32,
    pub(crate) bins: u32,
    pub(crate) sbins: u32,
    pub(crate) min_overlap: f32,
    pub(crate) spatial_allowed: u32,
    pub(crate) area_scale: f32,
}
const _: () = assert!(std::mem::size_of::<GpuParams>() == 64);

/// A reference as `sbvh.wgsl` stores it.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GpuRef {
    pub(crate) min: [f32; 3],
    pub(crate) tri: u32,
    pub(crate) max: [f32; 3],
    pub(crate) task: u32,
}
const _: () = assert!(std::mem::size_of::<GpuRef>() == 32);

/// A task (one node to split: its references `start..start + count`) as
/// `sbvh.wgsl` stores it.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GpuTask {
    pub(crate) start: u32,
    pub(crate) count: u32,
    pub(crate) node: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<GpuTask>() == 16);

/// A level's totals as `emit` writes them into the counts buffer, after
/// its four per-task counts (`Offsets` in `sbvh.wgsl`): references out,
/// leaf references and splits.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct LevelTotals {
    pub(crate) out: u32,
    pub(crate) leaf: u32,
    pub(crate) split: u32,
}
const _: () = assert!(std::mem::size_of::<LevelTotals>() == 12);

/// The SBVH level loop's state on the GPU (`Ctrl` in `sbvh.wgsl`, the
/// first [`CTRL_WORDS`] words of the counts buffer): the next level's
/// [`GpuParams`] word by word, the level, a failure, each scan's recursion
/// depth, and the workgroup counts of the next level's indirect dispatches
/// ([`ARG_PER_TASK`]...) and scans ([`SCAN_PLAN`]...).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GpuCtrl {
    pub(crate) params: [u32; 16],
    pub(crate) max_wg: u32,
    pub(crate) level: u32,
    /// The level whose references passed the budget, 0 if none.
    pub(crate) failed: u32,
    /// Its references.
    pub(crate) over: u32,
    pub(crate) scan_depth: [u32; 4],
    pub(crate) args: [u32; 4 * ARGS],
    pub(crate) scans: [u32; 4 * scan::MAX_LEVELS * scan::SLOT_WORDS as usize],
}
const _: () = assert!(std::mem::size_of::<GpuCtrl>() == 704);
const _: () = assert!(std::mem::size_of::<GpuParams>() == 16 * 4);

/// Slots of [`GpuCtrl::args`], as `ARG_*` in `sbvh.wgsl`: per task (plan,
/// choose, finalize, emit), `decide_small`, `decide` wide and one subgroup
/// wide, the big tasks' five passes, per reference (mark, scatter).
const ARG_PER_TASK: u64 = 0;
const ARG_SMALL: u64 = 1;
const ARG_WIDE: u64 = 2;
const ARG_NARROW: u64 = 3;
const ARG_BIG: u64 = 4;
const ARG_PER_REF: u64 = 5;
const ARGS: usize = 6;
/// Scans of a level, as `SCAN_*` in `sbvh.wgsl`: plan's flags, the
/// duplicates, mark's flags, the task counts.
const SCAN_PLAN: usize = 0;
const SCAN_DUPS: usize = 1;
const SCAN_MARK: usize = 2;
const SCAN_COUNTS: usize = 3;

/// Levels recorded into the first submission of a block: about its depth
/// without spatial splits (log2 of the triangles), so that most blocks
/// finish in one or two; later submissions record [`LEVELS_MORE`].
fn first_levels(n: u64) -> u32 {
    (64 - n.max(1).leading_zeros()).max(4)
}
const LEVELS_MORE: u32 = 8;

/// Builds the SBVH of one block with the `sbvh.wgsl` passes, one round of
/// passes per tree level. Every pass is an indirect dispatch whose counts
/// the previous level's `advance` wrote, so the host records many levels
/// per submission and reads back only the loop's state between them
/// (about `depth / 8 + 1` read-backs a block), not a level's totals each
/// level. Same algorithm as [`build_cpu`]; deterministic run to run.
pub fn build_gpu(ctx: &GpuContext, tris: &[Triangle], ids: &[u32], opt: &SbvhOptions) -> Result<BlockTree> {
    let n = tris.len();
    if n == 0 {
        return Ok(BlockTree::default());
    }
    opt.check(true)?;
    let r = bvh::max_refs(n, opt.split_budget) as u64;
    let stage = "sbvh";
    let size = GpuBuffers::new(n as u64, r);
    if size.decisions > ctx.max_binding_bytes() {
        return Err(Error::BlockTooLarge {
            triangles: n as u64,
            bytes: size.decisions,
            max_binding: ctx.max_binding_bytes(),
            max_triangles: max_block_triangles(ctx.max_binding_bytes(), opt),
        });
    }
    let rows: Vec<BlockTriangle> = tris.iter().zip(ids).map(|(t, &id)| BlockTriangle::new(t, id)).collect();
    // `size.tris` bytes.
    let tri_buf = ctx.upload(stage, bytemuck::cast_slice(&rows))?;
    let refs = ctx.buffer(stage, size.refs)?;
    let root_bounds = tris
        .iter()
        .fold(Aabb::EMPTY, |a, t| a.union(Aabb::of_points(&[t.vertex(0), t.vertex(1), t.vertex(2)])));
    let tasks = ctx.buffer(stage, size.tasks)?;
    ctx.write(
        stage,
        &tasks,
        0,
        bytemuck::bytes_of(&GpuTask { start: 0, count: n as u32, node: 0, _pad: 0 }),
    )?;
    let decisions = ctx.buffer(stage, size.decisions)?;
    let flags = ctx.buffer(stage, size.flags)?;
    let tcount = ctx.buffer(stage, size.counts)?;
    let leaf_out = ctx.buffer(stage, size.leaf_refs)?;
    let nodes = ctx.buffer(stage, size.nodes)?;
    let k = ctx.kernel(shaders::SBVH)?;
    let area = Area::of_block(&root_bounds);
    let first = GpuParams {
        n_tasks: 1,
        n_refs: n as u32,
        ref_in: 0,
        ref_out: r as u32,
        task_in: 0,
        task_out: r as u32,
        leaf_base: 0,
        node_base: 1,
        total_refs: n as u32,
        max_refs: r as u32,
        max_leaf: opt.max_leaf,
        bins: opt.bins,
        sbins: opt.spatial_bins,
        min_overlap: opt.alpha * area.of(&root_bounds),
        spatial_allowed: ((n as u64) < r) as u32,
        area_scale: area.0,
    };
    // Each scan over its section's largest length.
    let cap = scan_capacities(r);
    let scans = [
        scan::IndirectScan::new(ctx, &flags, cap[SCAN_PLAN])?,
        scan::IndirectScan::new(ctx, &tcount, cap[SCAN_DUPS])?,
        scan::IndirectScan::new(ctx, &flags, cap[SCAN_MARK])?,
        scan::IndirectScan::new(ctx, &tcount, cap[SCAN_COUNTS])?,
    ];
    let mut c0 = GpuCtrl::zeroed();
    c0.params = bytemuck::cast(first);
    c0.max_wg = ctx.max_workgroups();
    for (d, s) in c0.scan_depth.iter_mut().zip(&scans) {
        *d = s.depth();
    }
    // The loop's state lives at the start of `tcount`, which every pass
    // binds; `counts`, the workgroup counts the dispatches read, is a copy
    // of it taken after each `advance` (a dispatch cannot read its counts
    // from a buffer it binds for writing).
    ctx.write(stage, &tcount, 0, bytemuck::bytes_of(&c0))?;
    let ctrl = &tcount;
    let counts = ctx.control_buffer(stage, bytemuck::bytes_of(&c0))?;
    let ctrl_bytes = size_of::<GpuCtrl>() as u64;
    let params = ctx.uniform(stage, &first)?;
    let bind =
        ctx.bind(&k, &[&params, &tri_buf, &refs, &tasks, &decisions, &flags, &tcount, &leaf_out, &nodes])?;
    let narrow = if ctx.subgroup_size().unwrap_or(32) <= 8 { sbvh::DECIDE_8 } else { sbvh::DECIDE_32 };
    let arg = |slot: u64| bytes_of::<[u32; 4]>(slot);
    let scan_at = |s: usize| {
        std::mem::offset_of!(GpuCtrl, scans) as u64
            + bytes_of::<u32>(s as u64 * scan::MAX_LEVELS as u64 * scan::SLOT_WORDS)
    };
    let params_bytes = size_of::<GpuParams>() as u64;
    let args_at = std::mem::offset_of!(GpuCtrl, args) as u64;
    let level = |enc: &mut wgpu::CommandEncoder| -> Result<()> {
        let ind = |enc: &mut wgpu::CommandEncoder, entry, slot| {
            ctx.dispatch_indirect(enc, &k, entry, &bind, &counts, args_at + arg(slot))
        };
        ctx.copy(enc, ctrl, 0, &params, 0, params_bytes);
        ind(enc, sbvh::PLAN, ARG_PER_TASK)?;
        // Both of plan's sections: big tasks' chunks, medium tasks' ranks.
        scans[SCAN_PLAN].record(ctx, enc, &counts, scan_at(SCAN_PLAN))?;
        ind(enc, sbvh::DECIDE_SMALL, ARG_SMALL)?;
        // A workgroup per medium task (over SMALL_TASK_REFS references);
        // levels of small tasks take workgroups one subgroup wide, with
        // the same result.
        ind(enc, sbvh::DECIDE, ARG_WIDE)?;
        ind(enc, narrow, ARG_NARROW)?;
        // Big tasks' chunks: fewer than 2 × their references / CHUNK.
        for pass in [
            sbvh::BIG_BOUNDS,
            sbvh::BIG_OBJECT_BINS,
            sbvh::BIG_OBJECT_SPLIT,
            sbvh::BIG_SPATIAL_BINS,
            sbvh::BIG_SPATIAL_SPLIT,
        ] {
            ind(enc, pass, ARG_BIG)?;
        }
        scans[SCAN_DUPS].record(ctx, enc, &counts, scan_at(SCAN_DUPS))?;
        ind(enc, sbvh::CHOOSE, ARG_PER_TASK)?;
        ind(enc, sbvh::MARK, ARG_PER_REF)?;
        scans[SCAN_MARK].record(ctx, enc, &counts, scan_at(SCAN_MARK))?;
        ind(enc, sbvh::FINALIZE, ARG_PER_TASK)?;
        // Sections 1 to 3 (references out, leaf references, splits) in one
        // scan; `offsets` in sbvh.wgsl subtracts each section's first sum.
        scans[SCAN_COUNTS].record(ctx, enc, &counts, scan_at(SCAN_COUNTS))?;
        ind(enc, sbvh::EMIT, ARG_PER_TASK)?;
        ind(enc, sbvh::SCATTER, ARG_PER_REF)?;
        ctx.dispatch_bound(enc, &k, sbvh::ADVANCE, &bind, 1)?;
        ctx.copy(enc, ctrl, 0, &counts, 0, ctrl_bytes);
        Ok(())
    };
    let mut enc = ctx.encoder();
    ctx.dispatch_bound(&mut enc, &k, sbvh::INIT_REFS, &bind, GpuContext::groups(n as u64, 256))?;
    ctx.dispatch_bound(&mut enc, &k, sbvh::ARM, &bind, 1)?;
    ctx.copy(&mut enc, ctrl, 0, &counts, 0, ctrl_bytes);
    let mut batch = first_levels(n as u64);
    let state = loop {
        for _ in 0..batch {
            level(&mut enc)?;
        }
        ctx.run(stage, enc)?;
        let c: GpuCtrl = ctx.read_value(stage, ctrl, 0)?;
        if c.failed != 0 {
            return Err(Error::Internal {
                stage,
                what: format!("level {}: {} references over the budget of {r}", c.failed, c.over),
            });
        }
        let p: GpuParams = bytemuck::cast(c.params);
        if p.n_tasks == 0 {
            break p;
        }
        batch = LEVELS_MORE;
        enc = ctx.encoder();
    };
    let node_vec: Vec<Node> = ctx.read_pod(stage, &nodes, state.node_base as usize)?;
    let leaf_refs: Vec<GpuRef> = ctx.read_pod(stage, &leaf_out, state.leaf_base as usize)?;
    let tris_out = leaf_refs.iter().map(|x| rows[x.tri as usize]).collect();
    Ok(BlockTree { nodes: node_vec, tris: tris_out })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Box4` stands for `Aabb` in the CPU twin's bins only if glam's
    /// `Vec3A` and `Vec3` agree bit for bit, ties of signed zeros and NaN
    /// included; this pins that (a glam change would show here first).
    /// Also centroids, as `Sink` computes them.
    #[test]
    fn box4_unions_and_areas_are_aabbs_bit_for_bit() {
        let v = [0.0f32, -0.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1.5, -2.25, f32::MAX, 1e-40];
        let area = Area(0.5);
        for &a in &v {
            for &b in &v {
                for &c in &v {
                    let x = Aabb { min: Vec3::new(a, b, c), max: Vec3::new(c, a, b) };
                    let y = Aabb { min: Vec3::new(b, c, a), max: Vec3::new(a, a, c) };
                    let u = Box4::from(x).union(Box4::from(y)).aabb();
                    assert_eq!(u.to_bits(), x.union(y).to_bits(), "{x:?} {y:?}");
                    let b = Box4::from(x);
                    let c = Vec3::from((b.min + b.max) * 0.5);
                    assert_eq!(c.to_array().map(f32::to_bits), x.centroid().to_array().map(f32::to_bits));
                    // A NaN area's sign may differ (SIMD makes the default
                    // NaN negative); costs only compare, where NaN is NaN.
                    let (p, q) = (area.of4(&Box4::from(x)), area.of(&x));
                    assert!(p.to_bits() == q.to_bits() || (p.is_nan() && q.is_nan()), "{x:?}: {p} {q}");
                }
            }
        }
    }

    /// The WGSL constant `name` of the SBVH shader, a u32 literal.
    fn wgsl_u32(name: &str) -> u32 {
        let m = naga::front::wgsl::parse_str(&crate::gpu::shaders::SBVH.source()).unwrap();
        let c = m.constants.iter().find(|(_, c)| c.name.as_deref() == Some(name)).unwrap().1;
        match m.global_expressions[c.init] {
            naga::Expression::Literal(naga::Literal::U32(v)) => v,
            ref e => panic!("{name} is {e:?}"),
        }
    }

    #[test]
    fn the_shader_chunks_big_tasks_as_the_host_sizes_them() {
        assert_eq!(wgsl_u32("CHUNK") as u64, BIG_TASK_REFS);
        assert_eq!(wgsl_u32("SMALL") as u64, SMALL_TASK_REFS);
        // 12 box words and the larger (spatial) bins: 3 × 32 enter, exit
        // and 6 box words a bin.
        assert_eq!(wgsl_u32("PART_WORDS"), 12 + 3 * 32 * (2 + 6));
    }

    /// The shader reads and writes the loop's state (`GpuCtrl`) at word
    /// offsets of its own: they are the Rust layout's, and its slots the
    /// host's.
    #[test]
    fn the_shader_keeps_the_loop_state_where_the_host_reads_it() {
        let word = |bytes: usize| (bytes / 4) as u32;
        assert_eq!(wgsl_u32("CTRL_MAX_WG"), word(std::mem::offset_of!(GpuCtrl, max_wg)));
        assert_eq!(wgsl_u32("CTRL_LEVEL"), word(std::mem::offset_of!(GpuCtrl, level)));
        assert_eq!(wgsl_u32("CTRL_FAILED"), word(std::mem::offset_of!(GpuCtrl, failed)));
        assert_eq!(wgsl_u32("CTRL_OVER"), word(std::mem::offset_of!(GpuCtrl, over)));
        assert_eq!(wgsl_u32("CTRL_SCAN_DEPTH"), word(std::mem::offset_of!(GpuCtrl, scan_depth)));
        assert_eq!(wgsl_u32("CTRL_ARGS"), word(std::mem::offset_of!(GpuCtrl, args)));
        assert_eq!(wgsl_u32("CTRL_SCANS"), word(std::mem::offset_of!(GpuCtrl, scans)));
        assert_eq!(wgsl_u32("CTRL_WORDS") as u64, CTRL_WORDS);
        for (name, slot) in [
            ("ARG_PER_TASK", ARG_PER_TASK),
            ("ARG_SMALL", ARG_SMALL),
            ("ARG_WIDE", ARG_WIDE),
            ("ARG_NARROW", ARG_NARROW),
            ("ARG_BIG", ARG_BIG),
            ("ARG_PER_REF", ARG_PER_REF),
        ] {
            assert_eq!(wgsl_u32(name) as u64, slot, "{name}");
        }
        for (name, slot) in [
            ("SCAN_PLAN", SCAN_PLAN),
            ("SCAN_DUPS", SCAN_DUPS),
            ("SCAN_MARK", SCAN_MARK),
            ("SCAN_COUNTS", SCAN_COUNTS),
        ] {
            assert_eq!(wgsl_u32(name) as usize, slot, "{name}");
        }
        assert_eq!(wgsl_u32("SCAN_BLOCK") as u64, scan::BLOCK);
        assert_eq!(wgsl_u32("SCAN_LEVELS") as usize, scan::MAX_LEVELS);
    }

    #[test]
    fn options_are_checked_by_range_and_bins_only_for_the_gpu() {
        let d = SbvhOptions::default();
        let name = |o: SbvhOptions, gpu| match o.check(gpu) {
            Err(Error::InvalidOption { name, .. }) => Some(name),
            _ => None,
        };
        assert_eq!(name(d, true), None);
        assert_eq!(name(SbvhOptions { max_leaf: 0, ..d }, false), Some("leaf size"));
        assert_eq!(name(SbvhOptions { max_leaf: 256, ..d }, false), Some("leaf size"));
        assert_eq!(name(SbvhOptions { max_leaf: 255, ..d }, true), None);
        for b in [0.99, 4.01, f32::NAN] {
            assert_eq!(name(SbvhOptions { split_budget: b, ..d }, false), Some("split budget"));
        }
        assert_eq!(name(SbvhOptions { bins: 64, ..d }, false), None);
        assert_eq!(name(SbvhOptions { bins: 64, ..d }, true), Some("bins"));
        assert_eq!(name(SbvhOptions { spatial_bins: 1, ..d }, true), Some("bins"));
    }
}
