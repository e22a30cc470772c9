//! Stage 5 (paper §2.3; Stich, Friedrich, Dietrich 2009): one block's SBVH,
//! the CPU twin. Binned SAH over centroid bounds (object splits) and over
//! node bounds with triangles clipped to the bin planes (spatial splits,
//! chopped boxes from the actual triangle), the SBVH overlap test (a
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
use glam::Vec3;

/// Options of the per-block SBVH build.
///
/// Defaults, by measurement on the bundled dragon (202k triangles, one
/// block, CPU twin): `alpha = 1e-4` gives SAH 42.93 against 42.89 at
/// Stich's 1e-5 in half the time (0.54 s vs 1.13 s); `1e-3` 42.94 in 0.41 s.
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
    /// References may reach this multiple of the triangle count (≥ 1).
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
        SbvhOptions { max_leaf: 4, bins: 32, spatial_bins: 32, alpha: 1e-4, split_budget: 1.3 }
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

#[derive(Clone, Copy, Debug)]
struct Task {
    node: u32,
    start: usize,
    count: usize,
    bounds: Aabb,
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

/// Builds the SBVH of one block on `device`: [`build_gpu`] or [`build_cpu`].
pub fn build(device: &Device, tris: &[Triangle], ids: &[u32], opt: &SbvhOptions) -> Result<BlockTree> {
    opt.check(device.gpu().is_some())?;
    match device {
        Device::Gpu(ctx) => build_gpu(ctx, tris, ids, opt),
        Device::Cpu { .. } => Ok(build_cpu(tris, ids, opt)),
    }
}

/// Builds the SBVH of one block on the CPU.
pub fn build_cpu(tris: &[Triangle], ids: &[u32], opt: &SbvhOptions) -> BlockTree {
    let n = tris.len();
    if n == 0 {
        return BlockTree::default();
    }
    let verts: Vec<[Vec3; 3]> = tris.iter().map(|t| [t.vertex(0), t.vertex(1), t.vertex(2)]).collect();
    let mut refs: Vec<Ref> =
        verts.iter().enumerate().map(|(i, v)| Ref { b: Aabb::of_points(v), tri: i as u32 }).collect();
    let root_bounds = refs.iter().fold(Aabb::EMPTY, |a, r| a.union(r.b));
    let area = Area::of_block(&root_bounds);
    let min_overlap = opt.alpha * area.of(&root_bounds);
    let max_refs = bvh::max_refs(n, opt.split_budget);
    let mut total_refs = n;
    let mut nodes = vec![Node::default()];
    let mut leaf_refs: Vec<Ref> = Vec::with_capacity(n);
    let mut tasks = vec![Task { node: 0, start: 0, count: n, bounds: root_bounds }];
    let mut level = 0;
    while !tasks.is_empty() {
        // 1. Every task finds its best object split and, when the overlap
        //    test asks for one and budget is left, its best spatial split.
        let spatial_allowed = total_refs < max_refs && level < 64;
        let found: Vec<(Option<Split>, Option<Split>)> = par_map(&tasks, |t| {
            let r = &refs[t.start..t.start + t.count];
            let o = if t.count > 1 { object_split(r, opt.bins, area) } else { None };
            let s = match o {
                Some(o) if spatial_allowed && area.of(&o.left.intersection(o.right)) > min_overlap => {
                    // A side holding every ref would not make progress; the
                    // binned counts bound the partition's sides from above.
                    spatial_split(r, &verts, t.bounds, opt.spatial_bins, area).filter(|s| {
                        s.cost < o.cost && (s.n_left as usize) < t.count && (s.n_right as usize) < t.count
                    })
                }
                _ => None,
            };
            (o, s)
        });
        // 2. Spatial splits draw on the duplication budget by their binned
        //    counts (an upper bound of what they add): a task's split is
        //    taken when every candidate before it in task order, taken or
        //    not, and its own still fit. A prefix sum, as on the GPU.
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
        let budget = total_refs + before;
        // 3. Leaf or split, and the split's stable partition.
        let work: Vec<(&Task, Option<Split>)> = tasks.iter().zip(chosen).collect();
        let parts: Vec<Option<(Vec<Ref>, Vec<Ref>)>> = par_map(&work, |&(t, best)| {
            let r = &refs[t.start..t.start + t.count];
            let a = area.of(&t.bounds);
            let as_leaf = match best {
                None => t.count <= opt.max_leaf as usize || t.count == 1,
                Some(s) => t.count <= opt.max_leaf as usize && a * t.count as f32 <= a + s.cost,
            };
            if as_leaf {
                return None;
            }
            // No usable split (identical centroids, over the leaf size):
            // halve in order, which always makes progress.
            let halve = || (r[..t.count / 2].to_vec(), r[t.count / 2..].to_vec());
            let (left, right) = match best {
                Some(s) if s.spatial => {
                    let (l, rr) = partition_spatial(r, &verts, &s, area);
                    // A side as big as the node would not make progress.
                    if l.is_empty() || rr.is_empty() || l.len() == t.count || rr.len() == t.count {
                        object_split(r, opt.bins, area).map_or_else(halve, |o| partition_object(r, &o))
                    } else {
                        (l, rr)
                    }
                }
                Some(s) => partition_object(r, &s),
                None => halve(),
            };
            Some(if left.is_empty() || right.is_empty() { halve() } else { (left, right) })
        });
        // 4. Emit nodes and the next level's tasks in task order.
        let mut next_refs = Vec::with_capacity(budget);
        let mut next_tasks = Vec::with_capacity(tasks.len() * 2);
        for (t, part) in tasks.iter().zip(parts) {
            let node = &mut nodes[t.node as usize];
            node.min = t.bounds.min.to_array();
            node.max = t.bounds.max.to_array();
            let Some((left, right)) = part else {
                node.first = leaf_refs.len() as u32;
                node.count = t.count as u32;
                leaf_refs.extend_from_slice(&refs[t.start..t.start + t.count]);
                continue;
            };
            total_refs += left.len() + right.len() - t.count;
            let c = nodes.len() as u32;
            nodes[t.node as usize].first = c;
            nodes.push(Node::default());
            nodes.push(Node::default());
            for (k, side) in [left, right].into_iter().enumerate() {
                let bounds = side.iter().fold(Aabb::EMPTY, |a, r| a.union(r.b));
                next_tasks.push(Task {
                    node: c + k as u32,
                    start: next_refs.len(),
                    count: side.len(),
                    bounds,
                });
                next_refs.extend(side);
            }
        }
        refs = next_refs;
        tasks = next_tasks;
        level += 1;
    }
    let tris_out =
        leaf_refs.iter().map(|r| BlockTriangle::new(&tris[r.tri as usize], ids[r.tri as usize])).collect();
    BlockTree { nodes, tris: tris_out }
}

/// `items.iter().map(f)` on all cores, in order. Small inputs stay on
/// this thread.
fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if threads == 1 || items.len() < 2 {
        return items.iter().map(f).collect();
    }
    let per = items.len().div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> =
            items.chunks(per).map(|c| s.spawn(|| c.iter().map(&f).collect::<Vec<R>>())).collect();
        handles.into_iter().flat_map(|h| h.join().expect("SBVH worker panicked")).collect()
    })
}

/// Best binned SAH object split over the refs' centroid bounds, if any
/// axis has extent.
fn object_split(r: &[Ref], bins: u32, area: Area) -> Option<Split> {
    let cb = r.iter().fold(Aabb::EMPTY, |a, x| a.grow(x.b.centroid()));
    let bins = bins.clamp(2, 256) as usize;
    // One pass bins all three axes; an axis without extent (or NaN) is skipped.
    let ext = cb.max - cb.min;
    let live: [bool; 3] =
        std::array::from_fn(|a| ext[a].partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater));
    let scale: [f32; 3] = std::array::from_fn(|a| if live[a] { bins as f32 / ext[a] } else { 0.0 });
    let mut bb = [vec![Aabb::EMPTY; bins], vec![Aabb::EMPTY; bins], vec![Aabb::EMPTY; bins]];
    let mut bc = [vec![0u32; bins], vec![0u32; bins], vec![0u32; bins]];
    for x in r {
        let c = x.b.centroid();
        for axis in (0..3).filter(|&a| live[a]) {
            let k = (((c[axis] - cb.min[axis]) * scale[axis]) as usize).min(bins - 1);
            bb[axis][k] = bb[axis][k].union(x.b);
            bc[axis][k] += 1;
        }
    }
    let mut best: Option<Split> = None;
    for axis in (0..3).filter(|&a| live[a]) {
        sweep(&bb[axis], &bc[axis], &bc[axis], area, |i, left, right, nl, nr, cost| {
            if best.is_none_or(|b| cost < b.cost) {
                best = Some(Split {
                    axis,
                    bins: bins as u32,
                    plane: 0.0,
                    bin: i as u32,
                    cost,
                    left,
                    right,
                    n_left: nl,
                    n_right: nr,
                    spatial: false,
                });
            }
        });
    }
    best
}

/// Sweeps bin bounds and counts; calls `f(last left bin, L, R, NL, NR, cost)`
/// for each plane with both sides non-empty. `enter` counts refs starting
/// in a bin, `exit` refs ending in it (equal for object bins).
fn sweep(
    bb: &[Aabb],
    enter: &[u32],
    exit: &[u32],
    area: Area,
    mut f: impl FnMut(usize, Aabb, Aabb, u32, u32, f32),
) {
    let k = bb.len();
    let mut right_b = vec![Aabb::EMPTY; k];
    let mut right_n = vec![0u32; k];
    let (mut acc, mut cnt) = (Aabb::EMPTY, 0u32);
    for i in (1..k).rev() {
        acc = acc.union(bb[i]);
        cnt += exit[i];
        right_b[i] = acc;
        right_n[i] = cnt;
    }
    let (mut acc, mut cnt) = (Aabb::EMPTY, 0u32);
    for i in 0..k - 1 {
        acc = acc.union(bb[i]);
        cnt += enter[i];
        let (nr, rb) = (right_n[i + 1], right_b[i + 1]);
        if cnt == 0 || nr == 0 {
            continue;
        }
        let cost = area.of(&acc) * cnt as f32 + area.of(&rb) * nr as f32;
        f(i, acc, rb, cnt, nr, cost);
    }
}

/// The planes of `bins` spatial bins over `b` on `axis`.
fn planes(b: Aabb, axis: usize, bins: usize) -> Vec<f32> {
    let (lo, ext) = (b.min[axis], b.max[axis] - b.min[axis]);
    (1..bins).map(|k| lo + ext * (k as f32 / bins as f32)).collect()
}

/// Bin of a ref's min (planes at or below it) and max (planes below it).
fn bin_range(p: &[f32], lo: f32, hi: f32) -> (usize, usize) {
    let first = p.partition_point(|&x| x <= lo);
    let last = p.partition_point(|&x| x < hi).max(first);
    (first, last)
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
            l = l.grow(xl).grow(xh);
            r = r.grow(xl).grow(xh);
        }
    }
    let mut l = l.intersection(b);
    let mut r = r.intersection(b);
    l.max[axis] = l.max[axis].min(p);
    r.min[axis] = r.min[axis].max(p);
    (l, r)
}

/// Best binned spatial split over the node bounds.
fn spatial_split(r: &[Ref], verts: &[[Vec3; 3]], nb: Aabb, bins: u32, area: Area) -> Option<Split> {
    let bins = bins.clamp(2, 256) as usize;
    let mut best: Option<Split> = None;
    for axis in 0..3 {
        if (nb.max[axis] - nb.min[axis]).partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            continue;
        }
        let p = planes(nb, axis, bins);
        let mut bb = vec![Aabb::EMPTY; bins];
        let mut enter = vec![0u32; bins];
        let mut exit = vec![0u32; bins];
        for x in r {
            let (first, last) = bin_range(&p, x.b.min[axis], x.b.max[axis]);
            enter[first] += 1;
            exit[last] += 1;
            let mut rest = x.b;
            for (k, &plane) in p.iter().enumerate().take(last).skip(first) {
                let (l, rr) = split_box(&verts[x.tri as usize], rest, axis, plane);
                bb[k] = bb[k].union(l);
                rest = rr;
            }
            bb[last] = bb[last].union(rest);
        }
        sweep(&bb, &enter, &exit, area, |i, left, right, nl, nr, cost| {
            if best.is_none_or(|b| cost < b.cost) {
                best = Some(Split {
                    axis,
                    bins: bins as u32,
                    plane: p[i],
                    bin: i as u32,
                    cost,
                    left,
                    right,
                    n_left: nl,
                    n_right: nr,
                    spatial: true,
                });
            }
        });
    }
    best
}

fn partition_object(r: &[Ref], s: &Split) -> (Vec<Ref>, Vec<Ref>) {
    // The same bins as `object_split`, recomputed exactly.
    let cb = r.iter().fold(Aabb::EMPTY, |a, x| a.grow(x.b.centroid()));
    let bins = s.bins as usize;
    let scale = bins as f32 / (cb.max[s.axis] - cb.min[s.axis]);
    let (mut l, mut rr) = (Vec::with_capacity(s.n_left as usize), Vec::with_capacity(s.n_right as usize));
    for x in r {
        let k = (((x.b.centroid()[s.axis] - cb.min[s.axis]) * scale) as usize).min(bins - 1);
        if k <= s.bin as usize { l.push(*x) } else { rr.push(*x) }
    }
    (l, rr)
}

/// Spatial partition: refs wholly on one side go there; a straddling ref
/// goes wholly to one side when that is cheaper than duplicating it
/// (reference unsplitting, judged against the split's own boxes and counts
/// so that every ref decides independently), else it is clipped into both.
fn partition_spatial(r: &[Ref], verts: &[[Vec3; 3]], s: &Split, area: Area) -> (Vec<Ref>, Vec<Ref>) {
    let (a, p) = (s.axis, s.plane);
    let (al, ar) = (area.of(&s.left), area.of(&s.right));
    let (nl, nr) = (s.n_left as f32, s.n_right as f32);
    let dup_cost = al * nl + ar * nr;
    let (mut l, mut rr) = (Vec::with_capacity(s.n_left as usize), Vec::with_capacity(s.n_right as usize));
    for x in r {
        if x.b.max[a] <= p && x.b.min[a] < p {
            l.push(*x);
        } else if x.b.min[a] >= p {
            rr.push(*x);
        } else {
            let all_left = area.of(&s.left.union(x.b)) * nl + ar * (nr - 1.0);
            let all_right = al * (nl - 1.0) + area.of(&s.right.union(x.b)) * nr;
            if all_left < dup_cost && all_left <= all_right {
                l.push(*x);
            } else if all_right < dup_cost {
                rr.push(*x);
            } else {
                let (lb, rb) = split_box(&verts[x.tri as usize], x.b, a, p);
                if !lb.is_empty() {
                    l.push(Ref { b: lb, tri: x.tri });
                }
                if !rb.is_empty() {
                    rr.push(Ref { b: rb, tri: x.tri });
                }
            }
        }
    }
    (l, rr)
}

/// Bytes beside the buffers of [`GpuBuffers`]: the scans' scratch and the
/// level's parameters.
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
/// caps (see `sbvh.wgsl`).
const BIG_TASK_REFS: u64 = 1024;

/// Sections of the counts buffer (`tcount` in `sbvh.wgsl`) before the
/// level's totals: per task duplicates, references out, leaf references and
/// splits, each `n_tasks + 1` words (a task's count, then the scanned total).
const COUNT_SECTIONS: u64 = 4;

/// Word offset of counts section `k` (0 duplicates, 1 references out,
/// 2 leaf references, 3 splits) at a level of `n_tasks` tasks. The same
/// layout as `count_at` in `sbvh.wgsl`, which writes and reads it.
const fn count_section(k: u64, n_tasks: u64) -> u64 {
    k.saturating_mul(n_tasks.saturating_add(1))
}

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
    /// Two side flags per reference and a total, for the partition's scan.
    flags: u64,
    /// Four counts per task and a total each, for the per-task scans, and
    /// the level's [`LevelTotals`].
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

/// GPU bytes [`build_gpu`] allocates for a block of `n` triangles: its
/// buffers and the scans' scratch. At most 4,136 bytes plus
/// [`gpu_bytes_per_triangle`] a triangle.
pub fn gpu_bytes(n: u64, opt: &SbvhOptions) -> u64 {
    GpuBuffers::new(n, bvh::max_refs(n as usize, opt.split_budget) as u64)
        .total()
        .saturating_add(SCRATCH_BYTES)
}

/// The part of [`gpu_bytes`] that does not grow with the block.
pub(crate) const GPU_FIXED_BYTES: u64 = GpuBuffers::new(0, 0).total() + SCRATCH_BYTES;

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
/// decisions, one per possible task) to fit a `binding`-byte binding.
pub fn max_block_triangles(binding: u64, opt: &SbvhOptions) -> u64 {
    let decision = size_of::<GpuDecision>() as f64;
    let mut n = (binding as f64 / (decision * opt.split_budget.max(1.0) as f64)) as u64;
    while n > 1 && GpuBuffers::new(0, bvh::max_refs(n as usize, opt.split_budget) as u64).decisions > binding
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

/// Builds the SBVH of one block with the `sbvh.wgsl` passes: one round of
/// passes per tree level, the host only sizing and dispatching them.
/// Same algorithm as [`build_cpu`]; deterministic run to run.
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
    let min_overlap = opt.alpha * area.of(&root_bounds);
    let narrow = if ctx.subgroup_size().unwrap_or(32) <= 8 { sbvh::DECIDE_8 } else { sbvh::DECIDE_32 };
    let (mut n_tasks, mut n_refs) = (1u64, n as u64);
    let (mut leaf_total, mut node_total) = (0u64, 1u64);
    let mut level = 0u32;
    let mut flip = false;
    while n_tasks > 0 {
        let (rin, rout) = if flip { (r, 0) } else { (0, r) };
        let total_refs = leaf_total + n_refs;
        let params = ctx.uniform(
            stage,
            &GpuParams {
                n_tasks: n_tasks as u32,
                n_refs: n_refs as u32,
                ref_in: rin as u32,
                ref_out: rout as u32,
                task_in: rin as u32,
                task_out: rout as u32,
                leaf_base: leaf_total as u32,
                node_base: node_total as u32,
                total_refs: total_refs as u32,
                max_refs: r as u32,
                max_leaf: opt.max_leaf,
                bins: opt.bins,
                sbins: opt.spatial_bins,
                min_overlap,
                spatial_allowed: (total_refs < r && level < 64) as u32,
                area_scale: area.0,
            },
        )?;
        let b = [&params, &tri_buf, &refs, &tasks, &decisions, &flags, &tcount, &leaf_out, &nodes];
        let mut keep = Vec::new();
        let mut enc = ctx.encoder();
        if level == 0 {
            ctx.dispatch(&mut enc, &k, sbvh::INIT_REFS, &b, GpuContext::groups(n as u64, 256))?;
        }
        let per_task = GpuContext::groups(n_tasks, 256);
        let per_ref = GpuContext::groups(n_refs, 256);
        // Levels of small tasks (under 256 references on average) use
        // workgroups one subgroup wide; the result is the same.
        let decide = if n_refs < 256 * n_tasks { narrow } else { sbvh::DECIDE };
        ctx.dispatch(&mut enc, &k, sbvh::PLAN, &b, per_task)?;
        scan::record_at(ctx, &mut enc, &flags, 0, n_tasks + 1, &mut keep)?;
        ctx.dispatch(&mut enc, &k, decide, &b, n_tasks as u32)?;
        if n_refs > BIG_TASK_REFS {
            // Big tasks' chunks: fewer than 2 × their references / CHUNK.
            let chunks = GpuContext::groups(2 * n_refs, BIG_TASK_REFS);
            for pass in [
                sbvh::BIG_BOUNDS,
                sbvh::BIG_OBJECT_BINS,
                sbvh::BIG_OBJECT_SPLIT,
                sbvh::BIG_SPATIAL_BINS,
                sbvh::BIG_SPATIAL_SPLIT,
            ] {
                ctx.dispatch(&mut enc, &k, pass, &b, chunks)?;
            }
        }
        scan::record_at(ctx, &mut enc, &tcount, count_section(0, n_tasks), n_tasks + 1, &mut keep)?;
        ctx.dispatch(&mut enc, &k, sbvh::CHOOSE, &b, per_task)?;
        ctx.dispatch(&mut enc, &k, sbvh::MARK, &b, per_ref)?;
        scan::record_at(ctx, &mut enc, &flags, 0, 2 * (n_refs + 1), &mut keep)?;
        ctx.dispatch(&mut enc, &k, sbvh::FINALIZE, &b, per_task)?;
        // Sections 1 to 3 (references out, leaf references, splits) in one
        // scan; `offsets` in sbvh.wgsl subtracts each section's first sum.
        let (first, end) = (count_section(1, n_tasks), count_section(COUNT_SECTIONS, n_tasks));
        scan::record_at(ctx, &mut enc, &tcount, first, end - first, &mut keep)?;
        ctx.dispatch(&mut enc, &k, sbvh::EMIT, &b, per_task)?;
        ctx.dispatch(&mut enc, &k, sbvh::SCATTER, &b, per_ref)?;
        ctx.run(stage, enc)?;
        let totals: LevelTotals = ctx.read_value(stage, &tcount, totals_offset(n_tasks))?;
        let (out, leaves, splits) = (totals.out as u64, totals.leaf as u64, totals.split as u64);
        leaf_total += leaves;
        node_total += 2 * splits;
        n_refs = out;
        n_tasks = 2 * splits;
        flip = !flip;
        level += 1;
        if leaf_total + n_refs > r || node_total > 2 * r {
            return Err(Error::Internal {
                stage,
                what: format!("level {level}: {} references over the budget of {r}", leaf_total + n_refs),
            });
        }
    }
    let node_vec: Vec<Node> = ctx.read_pod(stage, &nodes, node_total as usize)?;
    let leaf_refs: Vec<GpuRef> = ctx.read_pod(stage, &leaf_out, leaf_total as usize)?;
    let tris_out = leaf_refs.iter().map(|x| rows[x.tri as usize]).collect();
    Ok(BlockTree { nodes: node_vec, tris: tris_out })
}

#[cfg(test)]
mod tests {
    use super::*;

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
        // 12 box words and the larger (spatial) bins: 3 × 32 enter, exit
        // and 6 box words a bin.
        assert_eq!(wgsl_u32("PART_WORDS"), 12 + 3 * 32 * (2 + 6));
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
