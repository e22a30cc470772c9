//! Block boundaries by the SAH ([`Cut::Sah`], the default): a host stage
//! after the sort, for both backends, that replaces the Morton-prefix
//! blocks by the subtrees of a top-down binned SAH split of the whole
//! scene, cut as soon as a subtree fits the budget's triangle capacity.
//!
//! Why: Morton blocks act as spatial-median splits for the top levels of
//! the MLBVH (every block boundary is a cell boundary), and their boxes
//! overlap wherever long triangles or interpenetrating objects reach out
//! of their cells. Measured with the whole build (CPU backend, SAH against
//! obvhs `medium_build()`, `cargo bench --bench build` scenes):
//!
//! | scene | budget | Morton blocks | SAH blocks |
//! |---|---|---|---|
//! | 5 dragons, 1.0M | 64 MiB | 0.882× (13) | 0.875× (13) |
//! | 35 dragons, 7.1M | 64 MiB | 0.951× (87) | 0.894× (86) |
//! | architecture, 1M | 64 MiB | 0.939× (13) | 0.937× (17) |
//! | architecture, 1M | 4 MiB | 1.012× (209) | 0.940× (187) |
//!
//! The split is object binning over the centroids of units (32 bins an
//! axis, the usual SAH cost of box half areas times triangle counts; a
//! range of more than 2^17 units is binned on an evenly strided sample of
//! about 2^17, then partitioned whole); a range whose centroids all
//! coincide is halved. A unit is one triangle up to [`MAX_UNITS`]
//! triangles, and beyond that a run of consecutive triangles of the
//! Morton order within one fine Morton cell ([`UnitRule`]), so the cut
//! holds at most 60 MiB (a box, a centroid, two indices and a start a
//! unit, and a destination in the streamed build) whatever the scene
//! size, and a build that streams the sorted triangles from disk
//! ([`super::external`]) cuts the same blocks as one in memory. Every
//! block holds at most the capacity, so the budget guarantees of
//! [`super::blocks`] hold. It is deterministic (exact min/max merges, a
//! stable partition), so both backends, which reach it with the same
//! sorted ids, give the same blocks. In memory it reads each triangle's
//! box once more from the source, by id (24 bytes a triangle while it
//! runs).

use super::blocks::Block;
use crate::bvh::Aabb;
use crate::error::Result;
use crate::scene::TriangleSource;
use glam::Vec3;
use rayon::prelude::*;

/// How the sorted triangles are cut into blocks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Cut {
    /// Subtrees of a top-down SAH split that fit the budget.
    #[default]
    Sah,
    /// The paper's cells of a Morton-prefix level, small ones merged
    /// ([`super::blocks`]).
    Morton,
}

/// Object bins an axis.
const BINS: usize = 32;
/// Ranges of at least this many triangles are binned in parallel chunks.
const PAR_CHUNK: usize = 1 << 15;
/// Triangles binned at most for one split (a bigger range is sampled).
const SAMPLE: usize = 1 << 17;

/// Bins of the three axes: bounds and counts.
#[derive(Clone)]
struct Bins {
    b: [[Aabb; BINS]; 3],
    n: [[u64; BINS]; 3],
}

impl Bins {
    fn new() -> Bins {
        Bins { b: [[Aabb::EMPTY; BINS]; 3], n: [[0; BINS]; 3] }
    }
    fn merge(mut self, o: Bins) -> Bins {
        for a in 0..3 {
            for k in 0..BINS {
                self.b[a][k] = self.b[a][k].union(o.b[a][k]);
                self.n[a][k] += o.n[a][k];
            }
        }
        self
    }
}

/// The bin of centroid coordinate `c` on an axis from `lo` with `scale`:
/// the SBVH's object binning.
fn bin_of(c: f32, lo: f32, scale: f32) -> usize {
    super::sbvh::object_bin(c, lo, scale, BINS - 1)
}

/// Most units the cut splits (about). A scene of more triangles is cut
/// in units of consecutive triangles of the Morton order ([`UnitRule`]),
/// so the cut's own arrays stay within 60 bytes a unit (60 MiB) whatever
/// the scene size, and a RAM-bounded build ([`super::external`]), which
/// gathers the units from a stream, cuts the same blocks as one in memory.
pub const MAX_UNITS: u64 = 1 << 20;

/// Where units start in the sorted triangles. Up to [`MAX_UNITS`]
/// triangles each is one. Past that, a unit holds at most `len`
/// triangles and never crosses a Morton cell boundary of `prefix` bits:
/// consecutive keys can lie far apart where the curve jumps between
/// cells, and one unit across a jump would stretch its block's box over
/// both sides (units of two consecutive triangles regardless of cells cost
/// 14% of the SAH on 35 dragons). `prefix` is the finest level with at
/// most `MAX_UNITS / 2` boundaries, and `len` keeps the rest within
/// `MAX_UNITS / 2` more.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UnitRule {
    pub prefix: u32,
    pub len: u64,
}

impl UnitRule {
    /// The rule for `n` sorted keys whose adjacent pairs share `hist[p]`
    /// times a prefix of exactly `p` bits (of 64; [`key_prefix`]).
    pub fn new(hist: &[u64; 65], n: u64) -> UnitRule {
        if n <= MAX_UNITS {
            return UnitRule { prefix: 65, len: 1 };
        }
        let half = MAX_UNITS / 2;
        let (mut prefix, mut below) = (0u32, 0u64);
        for (p, &h) in hist.iter().enumerate() {
            if below + h > half {
                break;
            }
            below += h;
            prefix = p as u32 + 1;
        }
        UnitRule { prefix, len: n.div_ceil(half) }
    }
    /// Whether the triangle after a unit of `held` triangles whose last
    /// key is `prev` starts a new unit, its key being `key`.
    pub fn starts(&self, held: u64, prev: u64, key: u64) -> bool {
        held == self.len || key_prefix(prev, key) < self.prefix
    }
}

/// Bits two sort keys share from the top (64 when equal).
pub fn key_prefix(a: u64, b: u64) -> u32 {
    (a ^ b).leading_zeros()
}

/// The histogram [`UnitRule::new`] takes, of sorted `keys`.
pub fn prefix_histogram(keys: &[u64]) -> [u64; 65] {
    keys.par_windows(2)
        .fold(
            || [0u64; 65],
            |mut h, w| {
                h[key_prefix(w[0], w[1]) as usize] += 1;
                h
            },
        )
        .reduce(
            || [0u64; 65],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        )
}

/// The cut's input: each unit's box, and where each starts in the sorted
/// triangles (`starts[u]..starts[u + 1]`, the last entry the count).
#[derive(Clone, Debug)]
pub struct Units {
    pub boxes: Vec<Aabb>,
    pub starts: Vec<u64>,
}

impl Units {
    /// Triangles of unit `u`.
    fn count(&self, u: u32) -> u64 {
        self.starts[u as usize + 1] - self.starts[u as usize]
    }
    fn triangles(&self) -> u64 {
        self.starts.last().copied().unwrap_or(0)
    }
}

/// Gathers [`Units`] from the sorted triangles, fed in order by their
/// keys and boxes, by a [`UnitRule`]: the in-memory cut and the streamed
/// blocking both build their units through it, so they cut the same.
pub(crate) struct UnitsBuilder {
    rule: UnitRule,
    starts: Vec<u64>,
    boxes: Vec<Aabb>,
    /// The open unit's box, and the last key fed.
    acc: Aabb,
    prev: u64,
    fed: u64,
}

impl UnitsBuilder {
    pub(crate) fn new(rule: UnitRule) -> UnitsBuilder {
        UnitsBuilder { rule, starts: vec![0], boxes: Vec::new(), acc: Aabb::EMPTY, prev: 0, fed: 0 }
    }
    /// The next sorted triangle: its key and box.
    pub(crate) fn push(&mut self, key: u64, b: Aabb) {
        let open = self.starts.last().copied().unwrap_or(0);
        if self.fed > 0 && self.rule.starts(self.fed - open, self.prev, key) {
            self.starts.push(self.fed);
            self.boxes.push(self.acc);
            self.acc = Aabb::EMPTY;
        }
        self.acc = self.acc.union(b);
        self.prev = key;
        self.fed += 1;
    }
    /// The units of every triangle fed.
    pub(crate) fn finish(mut self) -> Units {
        self.boxes.push(self.acc);
        self.starts.push(self.fed);
        Units { boxes: self.boxes, starts: self.starts }
    }
}

/// The cut's output: the units in their new order, and the blocks as
/// ranges of the triangles in that order.
#[derive(Clone, Debug, PartialEq)]
pub struct UnitCut {
    pub perm: Vec<u32>,
    pub blocks: Vec<Block>,
}

/// Cuts `ids` (and `keys`, sorted, kept beside them) into blocks of at
/// most `cap` triangles by the SAH, reading the triangles' boxes from
/// `source`; reorders both so that each block is a range, and returns the
/// blocks in order.
pub fn sah(
    source: &dyn TriangleSource,
    ids: &mut Vec<u32>,
    keys: &mut Vec<u64>,
    cap: u64,
) -> Result<Vec<Block>> {
    let n = ids.len();
    if n as u64 <= cap.max(1) {
        return Ok(vec![Block { start: 0, len: n as u64 }]);
    }
    // Boxes by id, then by unit.
    let max_id = ids.iter().copied().max().unwrap_or(0) as usize;
    let mut by_id = vec![Aabb::EMPTY; max_id + 1];
    source.for_each_chunk(&mut |c| {
        let b: Vec<Aabb> = c.triangles.par_iter().map(triangle_box).collect();
        for (b, &id) in b.into_iter().zip(c.ids) {
            if let Some(slot) = by_id.get_mut(id as usize) {
                *slot = b;
            }
        }
        Ok(())
    })?;
    let mut gather = UnitsBuilder::new(UnitRule::new(&prefix_histogram(keys), n as u64));
    for (&key, &id) in keys.iter().zip(ids.iter()) {
        gather.push(key, by_id[id as usize]);
    }
    drop(by_id);
    let units = gather.finish();
    let cut = sah_units(&units, cap);
    // Each unit's triangles, in the units' new order.
    let mut new_ids = Vec::with_capacity(n);
    let mut new_keys = Vec::with_capacity(n);
    for &u in &cut.perm {
        let r = units.starts[u as usize] as usize..units.starts[u as usize + 1] as usize;
        new_ids.extend_from_slice(&ids[r.clone()]);
        new_keys.extend_from_slice(&keys[r]);
    }
    (*ids, *keys) = (new_ids, new_keys);
    Ok(cut.blocks)
}

/// A triangle's box, as the cut bins it.
pub(crate) fn triangle_box(t: &crate::scene::Triangle) -> Aabb {
    Aabb::of_points(&[t.vertex(0), t.vertex(1), t.vertex(2)])
}

/// Cuts `units` into blocks of at most `cap` triangles by the SAH (a unit
/// of more than `cap` triangles is cut by count), depth first, left
/// before right, so the blocks come out in order.
pub fn sah_units(units: &Units, cap: u64) -> UnitCut {
    let cap = cap.max(1);
    let u = units.boxes.len();
    let boxes = &units.boxes[..];
    let cent: Vec<Vec3> = boxes.par_iter().map(|b| b.centroid()).collect();
    let mut perm: Vec<u32> = (0..u as u32).collect();
    let mut scratch = vec![0u32; u];
    let mut blocks = Vec::with_capacity((units.triangles().div_ceil(cap) * 2) as usize);
    let mut start = 0u64;
    let mut emit = |len: u64| {
        blocks.push(Block { start, len });
        start += len;
    };
    let all = cent.par_iter().fold(|| Aabb::EMPTY, |a, &c| a.grow(c)).reduce(|| Aabb::EMPTY, Aabb::union);
    let count = |i: u32| units.count(i);
    let mut stack = vec![(0usize, u, all, units.triangles())];
    while let Some((s, e, cb, tris)) = stack.pop() {
        if tris <= cap {
            emit(tris);
            continue;
        }
        if e - s == 1 {
            // One unit over the capacity: cut by count, in order.
            let mut left = tris;
            while left > 0 {
                emit(left.min(cap));
                left -= left.min(cap);
            }
            continue;
        }
        match split(&mut perm[s..e], cb, &cent, boxes, &count, &mut scratch[s..e]) {
            Some((m, cl, cr, lt)) => {
                stack.push((s + m, e, cr, tris - lt));
                stack.push((s, s + m, cl, lt));
            }
            // Equal centroids: halved by units, in order.
            None => {
                let m = (s + e) / 2;
                let lt: u64 = perm[s..m].iter().map(|&i| count(i)).sum();
                stack.push((m, e, cb, tris - lt));
                stack.push((s, m, cb, lt));
            }
        }
    }
    UnitCut { perm, blocks }
}

/// The best SAH split of the units `p` (centroid bounds `cb`, centroids
/// `cent`, boxes `boxes`, triangles `count`): partitions `p` stably in
/// place (through `scratch`) and returns the left side's length in units,
/// both sides' centroid bounds and the left side's triangles; `None` (and
/// `p` untouched) when every centroid coincides.
fn split(
    p: &mut [u32],
    cb: Aabb,
    cent: &[Vec3],
    boxes: &[Aabb],
    count: &(dyn Fn(u32) -> u64 + Sync),
    scratch: &mut [u32],
) -> Option<(usize, Aabb, Aabb, u64)> {
    let ext = cb.max - cb.min;
    let live: [bool; 3] = std::array::from_fn(|a| ext[a] > 0.0);
    if !live.iter().any(|&l| l) {
        return None;
    }
    let scale: [f32; 3] = std::array::from_fn(|a| if live[a] { BINS as f32 / ext[a] } else { 0.0 });
    let fill = |c: &[u32]| {
        let mut b = Bins::new();
        for &i in c {
            let (x, bx) = (cent[i as usize], boxes[i as usize]);
            for a in 0..3 {
                if live[a] {
                    let k = bin_of(x[a], cb.min[a], scale[a]);
                    b.b[a][k] = b.b[a][k].union(bx);
                    b.n[a][k] += count(i);
                }
            }
        }
        b
    };
    // A big range is binned on every `stride`-th triangle: the top cuts
    // of millions of triangles need the bins' shape, not every count, and
    // a fixed stride keeps it deterministic.
    let stride = (p.len() / SAMPLE).max(1);
    let bins = if stride > 1 {
        let sample: Vec<u32> = p.iter().step_by(stride).copied().collect();
        sample.par_chunks(PAR_CHUNK).map(fill).reduce(Bins::new, Bins::merge)
    } else if p.len() >= 2 * PAR_CHUNK {
        p.par_chunks(PAR_CHUNK).map(fill).reduce(Bins::new, Bins::merge)
    } else {
        fill(p)
    };
    let mut best: Option<(f32, usize, usize)> = None;
    for a in (0..3).filter(|&a| live[a]) {
        let mut right = [(Aabb::EMPTY, 0u64); BINS];
        let (mut acc, mut cnt) = (Aabb::EMPTY, 0u64);
        for k in (0..BINS).rev() {
            acc = acc.union(bins.b[a][k]);
            cnt += bins.n[a][k];
            right[k] = (acc, cnt);
        }
        let (mut acc, mut cnt) = (Aabb::EMPTY, 0u64);
        for k in 0..BINS - 1 {
            acc = acc.union(bins.b[a][k]);
            cnt += bins.n[a][k];
            let (rb, rn) = right[k + 1];
            if cnt == 0 || rn == 0 {
                continue;
            }
            let cost = acc.half_area() * cnt as f32 + rb.half_area() * rn as f32;
            if best.is_none_or(|b| cost < b.0) {
                best = Some((cost, a, k));
            }
        }
    }
    let (_, a, k) = best?;
    let left = |i: u32| bin_of(cent[i as usize][a], cb.min[a], scale[a]) <= k;
    // Stable partition in chunks: each chunk's left and right runs go to
    // its own slices of the left and right regions of `scratch`, in chunk
    // order, gathering each side's centroid bounds on the way.
    let chunks: Vec<&[u32]> = p.chunks(PAR_CHUNK).collect();
    let lefts: Vec<usize> = chunks.par_iter().map(|c| c.iter().filter(|&&i| left(i)).count()).collect();
    let l_total: usize = lefts.iter().sum();
    let (mut lrest, mut rrest) = scratch.split_at_mut(l_total);
    let mut outs = Vec::with_capacity(chunks.len());
    for (c, &lc) in chunks.iter().zip(&lefts) {
        let (lo, lt) = std::mem::take(&mut lrest).split_at_mut(lc);
        let (ro, rt) = std::mem::take(&mut rrest).split_at_mut(c.len() - lc);
        (lrest, rrest) = (lt, rt);
        outs.push((*c, lo, ro));
    }
    let (cl, cr, lt) = outs
        .into_par_iter()
        .map(|(c, lo, ro)| {
            let (mut li, mut ri, mut lt) = (0, 0, 0u64);
            let (mut bl, mut br) = (Aabb::EMPTY, Aabb::EMPTY);
            for &i in c {
                if left(i) {
                    lo[li] = i;
                    li += 1;
                    lt += count(i);
                    bl = bl.grow(cent[i as usize]);
                } else {
                    ro[ri] = i;
                    ri += 1;
                    br = br.grow(cent[i as usize]);
                }
            }
            (bl, br, lt)
        })
        .reduce(|| (Aabb::EMPTY, Aabb::EMPTY, 0), |x, y| (x.0.union(y.0), x.1.union(y.1), x.2 + y.2));
    p.copy_from_slice(scratch);
    Some((l_total, cl, cr, lt))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{SceneBuilder, synthetic::Soup};

    /// Blocks are consecutive, within the capacity, cover every triangle
    /// once, and come out the same run to run.
    #[test]
    fn blocks_fit_cover_and_repeat() {
        let soup = Soup::new(300_000, 5);
        let ids0: Vec<u32> = (0..300_000).collect();
        let keys0: Vec<u64> = (0..300_000).collect();
        let run = || {
            let (mut ids, mut keys) = (ids0.clone(), keys0.clone());
            let blocks = sah(&soup, &mut ids, &mut keys, 40_000).unwrap();
            (ids, keys, blocks)
        };
        let (ids, keys, blocks) = run();
        let mut next = 0;
        for b in &blocks {
            assert_eq!(b.start, next);
            assert!(b.len >= 1 && b.len <= 40_000, "{b:?}");
            next += b.len;
        }
        assert_eq!(next, 300_000);
        // Keys moved with their ids.
        assert!(ids.iter().zip(&keys).all(|(&i, &k)| i as u64 == k));
        let mut sorted = ids.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, ids0);
        assert_eq!(run(), (ids, keys, blocks));
    }

    /// Triangles whose centroids all coincide are halved by count.
    #[test]
    fn equal_centroids_are_halved() {
        let mut b = SceneBuilder::new();
        for i in 0..1000 {
            let s = 1.0 + i as f32;
            b.push(Vec3::new(-s, 0.0, 0.0), Vec3::new(s, 0.0, 0.0), Vec3::new(0.0, 0.0, 1.0)).unwrap();
        }
        let scene = b.finish().unwrap();
        let (mut ids, mut keys): (Vec<u32>, Vec<u64>) = ((0..1000).collect(), vec![0; 1000]);
        // Centroids (0, 0, 0.5): one point.
        let blocks = sah(&scene, &mut ids, &mut keys, 300).unwrap();
        let lens: Vec<u64> = blocks.iter().map(|b| b.len).collect();
        assert_eq!(lens, [250, 250, 250, 250]);
        assert_eq!(ids, (0..1000).collect::<Vec<u32>>());
    }
}
