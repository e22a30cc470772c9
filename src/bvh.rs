//! The tree layouts shared with WGSL, their validation and the SAH.
//! [`Node`] and [`BlockTriangle`] are declared once in WGSL too, in
//! `shaders/layout.wgsl`; [`crate::gpu::layout`] registers both and
//! `tests/shaders.rs` checks them against it.
//!
//! A block's tree is a binary BVH of [`Node`]s, 32 bytes each, with the
//! two children of an inner node next to each other; its leaves point into
//! the block's [`BlockTriangle`]s, stored in leaf order (a triangle that a
//! spatial split duplicated appears once per leaf that references it).
//!
//! **SAH**, used wherever mlbvh prints one:
//! `(Ci·ΣA_inner + Ct·ΣN·A_leaf) / A_root` with half surface areas and
//! Ci = Ct = 1 ([`sah`]).

use glam::Vec3;

/// A BVH node. `count == 0`: inner node, children at `first` and
/// `first + 1`. `count > 0`: leaf over `count` triangles from `first`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Node {
    pub min: [f32; 3],
    pub first: u32,
    pub max: [f32; 3],
    pub count: u32,
}
const _: () = assert!(std::mem::size_of::<Node>() == 32);

impl Node {
    pub fn is_leaf(&self) -> bool {
        self.count > 0
    }
    pub fn aabb(&self) -> Aabb {
        Aabb { min: Vec3::from_array(self.min), max: Vec3::from_array(self.max) }
    }
}

/// A triangle of a block in leaf order, with its original triangle id.
/// Three 16-byte rows, as WGSL reads `array<vec4<f32>>`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BlockTriangle {
    pub v0: [f32; 3],
    pub id: u32,
    pub v1: [f32; 3],
    pub _pad1: u32,
    pub v2: [f32; 3],
    pub _pad2: u32,
}
const _: () = assert!(std::mem::size_of::<BlockTriangle>() == 48);

impl BlockTriangle {
    pub fn new(t: &crate::Triangle, id: u32) -> Self {
        BlockTriangle { v0: t.v[0], id, v1: t.v[1], _pad1: 0, v2: t.v[2], _pad2: 0 }
    }
    pub fn vertices(&self) -> [Vec3; 3] {
        [Vec3::from_array(self.v0), Vec3::from_array(self.v1), Vec3::from_array(self.v2)]
    }
}

/// An axis-aligned box; empty when `min > max` on an axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb { min: Vec3::splat(f32::INFINITY), max: Vec3::splat(f32::NEG_INFINITY) };

    pub fn of_points(p: &[Vec3]) -> Aabb {
        p.iter().fold(Aabb::EMPTY, |b, &q| b.grow(q))
    }
    pub fn grow(self, p: Vec3) -> Aabb {
        Aabb { min: self.min.min(p), max: self.max.max(p) }
    }
    pub fn union(self, o: Aabb) -> Aabb {
        Aabb { min: self.min.min(o.min), max: self.max.max(o.max) }
    }
    pub fn intersection(self, o: Aabb) -> Aabb {
        Aabb { min: self.min.max(o.min), max: self.max.min(o.max) }
    }
    pub fn is_empty(&self) -> bool {
        self.min.cmpgt(self.max).any()
    }
    /// Half the surface area; 0 for an empty box.
    pub fn half_area(&self) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        let d = self.max - self.min;
        d.x * d.y + d.y * d.z + d.z * d.x
    }
    pub fn centroid(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }
    pub fn contains(&self, o: &Aabb) -> bool {
        o.is_empty() || (self.min.cmple(o.min).all() && self.max.cmpge(o.max).all())
    }
    /// The six floats as bits (min, then max), for exact comparison.
    pub fn to_bits(&self) -> [u32; 6] {
        let (a, b) = (self.min.to_array(), self.max.to_array());
        [a[0], a[1], a[2], b[0], b[1], b[2]].map(f32::to_bits)
    }
}

/// `2^-e` for `x` in `[2^e, 2^(e+1))`, from the bits (a power of two, so
/// scaling by it is exact): the builder's areas and the intersection's
/// products use it to stay in f32's range whatever the scene's scale.
/// 2^-126 for `x` at or past 2^126 (its exact value would be subnormal);
/// 1 where `x` is 0, subnormal or not finite. `pow2_recip` in
/// trace_common.wgsl is its twin.
pub(crate) fn pow2_recip(x: f32) -> f32 {
    let e = (x.to_bits() >> 23) & 0xff;
    if e == 0 || e == 255 { 1.0 } else { f32::from_bits((254 - e).max(1) << 23) }
}

/// Whether `min..max` is a box a node, a block or a scene may have: every
/// coordinate finite and `min <= max` on every axis. Branch-free, as the
/// reader runs it over every node of every block it reads.
pub(crate) fn is_sound_box(min: &[f32; 3], max: &[f32; 3]) -> bool {
    (0..3).fold(true, |ok, k| ok & min[k].is_finite() & max[k].is_finite() & (min[k] <= max[k]))
}

/// Most references a block's SBVH of `triangles` triangles holds under a
/// split budget of `split_budget` (below 1 counts as 1; never fewer than
/// the triangles): the budget's multiple, or with any budget above 1 at
/// least [`MIN_SPLIT_REFS`] more than the triangles. The bound
/// `builder::sbvh` builds within on both backends, and the one `format`'s
/// verify checks every block of a version 2 file against.
///
/// The floor is for small blocks of large triangles: a block of 46 plaza
/// triangles fanned from one vertex (`synthetic::Architecture` at 4 MiB)
/// had room for 13 duplicates, and its SBVH cost 12.1 of the scene's SAH
/// of 61.9; with 256 it costs 7.4 (the scene 57.1).
pub(crate) fn max_refs(triangles: usize, split_budget: f32) -> usize {
    let by_budget = max_refs_v1(triangles, split_budget);
    if split_budget > 1.0 { by_budget.max(triangles.saturating_add(MIN_SPLIT_REFS)) } else { by_budget }
}

/// Duplicates a block may always hold when its split budget is above 1
/// ([`max_refs`]).
pub(crate) const MIN_SPLIT_REFS: usize = 256;

/// [`max_refs`] of format version 1, without the floor: the bound a
/// version 1 file's blocks are verified against.
pub(crate) fn max_refs_v1(triangles: usize, split_budget: f32) -> usize {
    ((triangles as f64 * split_budget.max(1.0) as f64) as usize).max(triangles)
}

/// SAH of a tree: `(ΣA_inner + ΣN·A_leaf) / A_root` (half areas, Ci = Ct = 1).
pub fn sah(nodes: &[Node]) -> f64 {
    let Some(root) = nodes.first() else { return 0.0 };
    let sums = sah_sums(nodes);
    let a = half_area_f64(&root.aabb());
    if a > 0.0 { (sums.inner + sums.leaf) / a } else { 0.0 }
}

/// Half area in f64, so scenes near f32's range still get a finite SAH.
pub fn half_area_f64(b: &Aabb) -> f64 {
    if b.is_empty() {
        return 0.0;
    }
    let d = b.max.as_dvec3() - b.min.as_dvec3();
    d.x * d.y + d.y * d.z + d.z * d.x
}

/// A tree's SAH sums in absolute half areas (not yet over the root's), so
/// trees can be combined: [`sah_sums`], read by [`crate::format::mlbvh_sah`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SahSums {
    /// ΣA over inner nodes.
    pub inner: f64,
    /// ΣN·A over leaves, N a leaf's reference count.
    pub leaf: f64,
}

/// The [`SahSums`] of a tree's nodes.
pub fn sah_sums(nodes: &[Node]) -> SahSums {
    let mut s = SahSums::default();
    for n in nodes {
        let a = half_area_f64(&n.aabb());
        if n.is_leaf() { s.leaf += a * n.count as f64 } else { s.inner += a }
    }
    s
}

/// Depth of the deepest leaf reachable from node 0 (root = 0); 0 for an
/// empty tree. Links past the end are ignored.
pub fn depth(nodes: &[Node]) -> usize {
    let mut best = 0;
    let mut stack = vec![(0usize, 0usize)];
    while let Some((i, d)) = stack.pop() {
        let Some(n) = nodes.get(i) else { continue };
        best = best.max(d);
        if !n.is_leaf() && d < nodes.len() {
            stack.extend([(n.first as usize, d + 1), (n.first as usize + 1, d + 1)]);
        }
    }
    best
}

/// Statistics of a valid tree.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TreeStats {
    pub nodes: usize,
    pub leaves: usize,
    pub references: usize,
    pub max_depth: usize,
    pub mean_leaf_depth: f64,
    pub max_leaf_size: usize,
    pub sah: f64,
}

/// Checks a tree over `tris`: every node reached once, finite boxes with
/// min <= max, children inside their parent, leaves covering their triangles, every triangle slot
/// referenced exactly once, and (when given) every id of `ids` referenced.
pub fn validate(nodes: &[Node], tris: &[BlockTriangle], ids: Option<&[u32]>) -> Result<TreeStats, String> {
    if nodes.is_empty() {
        return if tris.is_empty() { Ok(TreeStats::default()) } else { Err("no nodes but triangles".into()) };
    }
    let mut seen = vec![false; nodes.len()];
    let mut slot = vec![false; tris.len()];
    let mut stats = TreeStats { nodes: nodes.len(), sah: sah(nodes), ..Default::default() };
    let mut depth_sum = 0usize;
    let mut leaf_box = vec![Aabb::EMPTY; tris.len()];
    let mut stack = vec![(0u32, 0usize)];
    while let Some((i, depth)) = stack.pop() {
        let n = nodes.get(i as usize).ok_or(format!("node index {i} out of range"))?;
        if std::mem::replace(&mut seen[i as usize], true) {
            return Err(format!("node {i} reached twice"));
        }
        stats.max_depth = stats.max_depth.max(depth);
        let b = n.aabb();
        // An inverted box would pass `contains` as empty; NaN would not
        // compare at all.
        if !is_sound_box(&n.min, &n.max) {
            return Err(format!("node {i} box {:?}..{:?} is not finite with min <= max", n.min, n.max));
        }
        if n.is_leaf() {
            stats.leaves += 1;
            depth_sum += depth;
            stats.max_leaf_size = stats.max_leaf_size.max(n.count as usize);
            let (s, e) = (n.first as u64, n.first as u64 + n.count as u64);
            if e > tris.len() as u64 {
                return Err(format!("leaf {i} triangles {s}..{e} out of range"));
            }
            let (s, e) = (s as usize, e as usize);
            for k in s..e {
                if std::mem::replace(&mut slot[k], true) {
                    return Err(format!("triangle slot {k} in two leaves"));
                }
                leaf_box[k] = b;
            }
        } else {
            let c = n.first as usize;
            if c == 0 || c + 1 >= nodes.len() {
                return Err(format!("node {i} children {c}, {} out of range", c + 1));
            }
            for k in [c, c + 1] {
                if !b.contains(&nodes[k].aabb()) {
                    return Err(format!("node {k} is not inside its parent {i}"));
                }
                stack.push((k as u32, depth + 1));
            }
        }
    }
    if let Some(k) = seen.iter().position(|s| !s) {
        return Err(format!("node {k} is unreachable"));
    }
    if let Some(k) = slot.iter().position(|s| !s) {
        return Err(format!("triangle slot {k} is in no leaf"));
    }
    // A triangle split by spatial splits lies in several leaves, each
    // holding a clipped part: together their boxes must cover the whole
    // triangle (its vertices lie exactly on one side of every plane).
    let mut by_id: Vec<(u32, usize)> = tris.iter().enumerate().map(|(k, t)| (t.id, k)).collect();
    by_id.sort_unstable();
    for run in by_id.chunk_by(|a, b| a.0 == b.0) {
        let cover = run.iter().fold(Aabb::EMPTY, |a, &(_, k)| a.union(leaf_box[k]));
        let t = Aabb::of_points(&tris[run[0].1].vertices());
        if !cover.contains(&t) {
            return Err(format!("the leaves of triangle {} do not contain it", run[0].0));
        }
    }
    stats.references = tris.len();
    stats.mean_leaf_depth = depth_sum as f64 / stats.leaves.max(1) as f64;
    if let Some(ids) = ids {
        let mut have: Vec<u32> = tris.iter().map(|t| t.id).collect();
        have.sort_unstable();
        have.dedup();
        let mut want = ids.to_vec();
        want.sort_unstable();
        if let Some(id) = want.iter().find(|id| have.binary_search(id).is_err()) {
            return Err(format!("triangle {id} is referenced by no leaf"));
        }
    }
    Ok(stats)
}
