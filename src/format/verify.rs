//! [`MlbvhFile::verify`]: every field of a `.mlbvh` checked against the
//! others, as `docs/FORMAT.md` ("What verify checks") lists them. Each
//! problem is one line naming the field, the block and the node.

use super::{ALIGN, BlockData, BlockEntry, FLAG_SPATIAL_SPLITS, Header, MlbvhFile};
use crate::bvh::{self, Aabb, Node};
use crate::error::{Error, Result};

pub(super) fn verify(f: &MlbvhFile) -> Result<()> {
    let format = |what: String| Error::Format { path: f.path().to_path_buf(), what };
    let h = f.header();
    let table = f.blocks();
    check_header(h).map_err(|w| format(format!("header: {w}")))?;
    check_table(h, table).map_err(format)?;
    check_top(h, f.top(), table).map_err(format)?;
    let mut ids = IdSet::new(h.input_triangles, f.actual_len());
    let mut sums = Vec::with_capacity(table.len());
    for (i, e) in table.iter().enumerate() {
        let i = i as u32;
        let corrupt = |what: String| Error::CorruptBlock { path: f.path().to_path_buf(), block: i, what };
        // Checksum and the tracer's checks (check_block) first.
        let b = f.read_block(i)?;
        let distinct = check_block_deep(h, e, &b).map_err(corrupt)?;
        check_padding(f, e).map_err(corrupt)?;
        if let Some(id) = ids.insert(i, &distinct) {
            let other = (0..i).find(|&j| f.read_block(j).is_ok_and(|o| o.tris.iter().any(|t| t.id == id)));
            let other = other.map_or("an earlier block".into(), |j| format!("block {j}"));
            return Err(corrupt(format!("triangle id {id} is in two blocks (this one and {other})")));
        }
        sums.push(bvh::sah_sums(&b.nodes));
    }
    if let Some((id, a, b)) = ids.finish() {
        let what = format!("triangle id {id} is in two blocks ({a} and {b})");
        return Err(Error::CorruptBlock { path: f.path().to_path_buf(), block: b, what });
    }
    // The same sum the builder took, in the same order: equal to the bit.
    let sah = super::mlbvh_sah(f.top(), &sums);
    if sah != h.sah {
        return Err(format(format!("header: sah {} but the file's trees give {sah}", h.sah)));
    }
    f.check_complete()
}

/// The header's fields on their own and against each other.
fn check_header(h: &Header) -> std::result::Result<(), String> {
    if h.flags & !FLAG_SPATIAL_SPLITS != 0 {
        return Err(format!("flags {:#x} has bits this reader does not know", h.flags));
    }
    if let Some(k) = h.reserved.iter().position(|&b| b != 0) {
        return Err(format!("reserved byte {k} is {}, not zero", h.reserved[k]));
    }
    // Triangle ids are u32 below input_triangles, and u32::MAX is the
    // miss marker.
    if !(1..=crate::scene::MAX_TRIANGLE_IDS).contains(&h.input_triangles) {
        return Err(format!("input_triangles {} is not in 1..=2^32-1", h.input_triangles));
    }
    if h.triangles == 0 || h.triangles > h.input_triangles {
        return Err(format!("triangles {} is not in 1..=input_triangles {}", h.triangles, h.input_triangles));
    }
    if h.references < h.triangles {
        return Err(format!("references {} is fewer than triangles {}", h.references, h.triangles));
    }
    let split = h.flags & FLAG_SPATIAL_SPLITS != 0;
    if split != (h.references > h.triangles) {
        return Err(format!(
            "flags: the spatial-split bit is {} but references {} and triangles {} say otherwise",
            if split { "set" } else { "clear" },
            h.references,
            h.triangles
        ));
    }
    if !(1..=255).contains(&h.leaf_size) {
        return Err(format!("leaf_size {} is not in 1..=255", h.leaf_size));
    }
    if !(h.split_budget >= 1.0 && h.split_budget <= 4.0) {
        return Err(format!("split_budget {} is not in 1..=4", h.split_budget));
    }
    if h.gpu_budget < crate::MIN_BUDGET_BYTES {
        return Err(format!(
            "gpu_budget {} is below the minimum of {} bytes",
            h.gpu_budget,
            crate::MIN_BUDGET_BYTES
        ));
    }
    if !bvh::is_sound_box(&h.scene_min, &h.scene_max) {
        return Err(format!("scene box {:?}..{:?} is not finite with min <= max", h.scene_min, h.scene_max));
    }
    if !(h.sah.is_finite() && h.sah > 0.0) {
        return Err(format!("sah {} is not a positive finite number", h.sah));
    }
    Ok(())
}

/// The block table: sections one after another from the first 4 KiB
/// boundary after the table, each padded to 4 KiB, ending at `file_len`;
/// counts within the split budget and summing to the header's; boxes
/// finite, their union the scene box.
fn check_table(h: &Header, table: &[BlockEntry]) -> std::result::Result<(), String> {
    let mut next = super::blocks_start(h.blocks);
    let (mut tris, mut refs) = (0u64, 0u64);
    let mut union = Aabb::EMPTY;
    for (i, e) in table.iter().enumerate() {
        let bad = |what: String| format!("block table entry {i}: {what}");
        if e.offset != next {
            return Err(bad(format!("offset {} but the previous section ends (padded) at {next}", e.offset)));
        }
        // open() checked offset + length <= file_len.
        next = (e.offset + e.length)
            .checked_next_multiple_of(ALIGN)
            .ok_or_else(|| bad("section ends past u64".into()))?;
        if e.triangles == 0 || e.references < e.triangles {
            return Err(bad(format!(
                "triangles {} and references {}: a block has at least one triangle, each referenced",
                e.triangles, e.references
            )));
        }
        let most = if h.version == 1 {
            bvh::max_refs_v1(e.triangles as usize, h.split_budget)
        } else {
            bvh::max_refs(e.triangles as usize, h.split_budget)
        } as u64;
        if e.references as u64 > most {
            return Err(bad(format!(
                "references {} for {} triangles, more than split_budget {} allows ({most})",
                e.references, e.triangles, h.split_budget
            )));
        }
        if e.length > h.gpu_budget {
            return Err(bad(format!(
                "a section of {} bytes cannot fit the header's gpu_budget {}",
                e.length, h.gpu_budget
            )));
        }
        if !bvh::is_sound_box(&e.min, &e.max) {
            return Err(bad(format!("box {:?}..{:?} is not finite with min <= max", e.min, e.max)));
        }
        tris += e.triangles as u64;
        refs += e.references as u64;
        union = union.union(Aabb { min: e.min.into(), max: e.max.into() });
    }
    if next != h.file_len {
        return Err(format!(
            "header: file_len {} but the last block's section ends (padded) at {next}",
            h.file_len
        ));
    }
    if tris != h.triangles {
        return Err(format!("header: triangles {} but the block table's entries sum to {tris}", h.triangles));
    }
    if refs != h.references {
        return Err(format!(
            "header: references {} but the block table's entries sum to {refs}",
            h.references
        ));
    }
    if union.min.to_array() != h.scene_min || union.max.to_array() != h.scene_max {
        return Err(format!(
            "header: scene box {:?}..{:?} is not the union of the blocks' boxes {:?}..{:?}",
            h.scene_min,
            h.scene_max,
            union.min.to_array(),
            union.max.to_array()
        ));
    }
    Ok(())
}

/// The top-level tree's boxes (its links were checked on open): finite,
/// each inner node's holding its children's, each leaf's its block's, the
/// root's the scene box.
fn check_top(h: &Header, top: &[Node], table: &[BlockEntry]) -> std::result::Result<(), String> {
    for (i, n) in top.iter().enumerate() {
        if !bvh::is_sound_box(&n.min, &n.max) {
            return Err(format!(
                "top-level node {i}: box {:?}..{:?} is not finite with min <= max",
                n.min, n.max
            ));
        }
        if n.is_leaf() {
            let e = &table[n.first as usize];
            if n.min != e.min || n.max != e.max {
                return Err(format!(
                    "top-level leaf {i}: box {:?}..{:?} is not block {}'s box {:?}..{:?}",
                    n.min, n.max, n.first, e.min, e.max
                ));
            }
        } else {
            for c in [n.first as usize, n.first as usize + 1] {
                if !n.aabb().contains(&top[c].aabb()) {
                    return Err(format!(
                        "top-level node {i}: child {c}'s box {:?}..{:?} is not inside {:?}..{:?}",
                        top[c].min, top[c].max, n.min, n.max
                    ));
                }
            }
        }
    }
    if let Some(r) = top.first()
        && (r.min != h.scene_min || r.max != h.scene_max)
    {
        return Err(format!(
            "header: scene box {:?}..{:?} is not the top-level root's box {:?}..{:?}",
            h.scene_min, h.scene_max, r.min, r.max
        ));
    }
    Ok(())
}

/// What `read_block` leaves to verify: finite vertices and zero padding
/// words, the tree's geometry ([`bvh::validate`]: children inside their
/// parents, leaves covering their triangles, every slot in one leaf), the
/// root box of the table entry, leaves within the leaf size, and the
/// entry's count of distinct ids. Returns the block's ids, sorted, once.
fn check_block_deep(h: &Header, e: &BlockEntry, b: &BlockData) -> std::result::Result<Vec<u32>, String> {
    for (k, t) in b.tris.iter().enumerate() {
        if let Some(v) = [t.v0, t.v1, t.v2].iter().find(|v| !v.iter().all(|c| c.is_finite())) {
            return Err(format!("triangle slot {k} (id {}): vertex {v:?} is not finite", t.id));
        }
        if t._pad1 != 0 || t._pad2 != 0 {
            return Err(format!(
                "triangle slot {k} (id {}): padding words {} and {} are not zero",
                t.id, t._pad1, t._pad2
            ));
        }
    }
    bvh::validate(&b.nodes, &b.tris, None)?;
    let root = &b.nodes[0];
    if root.min != e.min || root.max != e.max {
        return Err(format!(
            "root box {:?}..{:?} is not its table entry's box {:?}..{:?}",
            root.min, root.max, e.min, e.max
        ));
    }
    if let Some((k, n)) = b.nodes.iter().enumerate().find(|(_, n)| n.count > h.leaf_size) {
        return Err(format!(
            "node {k}: a leaf of {} references, more than the header's leaf_size {}",
            n.count, h.leaf_size
        ));
    }
    let mut ids: Vec<u32> = b.tris.iter().map(|t| t.id).collect();
    ids.sort_unstable();
    ids.dedup();
    if ids.len() != e.triangles as usize {
        return Err(format!(
            "its table entry says {} triangles but it holds {} distinct ids",
            e.triangles,
            ids.len()
        ));
    }
    Ok(ids)
}

/// The bytes between a section's end and the next 4 KiB boundary (or the
/// file's end) are zero: nothing hides where no checksum looks.
fn check_padding(f: &MlbvhFile, e: &BlockEntry) -> std::result::Result<(), String> {
    let end = e.offset + e.length;
    let pad_end = end.next_multiple_of(ALIGN).min(f.actual_len());
    if pad_end <= end {
        return Ok(());
    }
    let pad = f.read_at(end, pad_end - end).map_err(|x| format!("cannot read its section padding: {x}"))?;
    match pad.iter().position(|&b| b != 0) {
        Some(k) => {
            Err(format!("section padding byte {k} (file offset {}) is {}, not zero", end + k as u64, pad[k]))
        }
        None => Ok(()),
    }
}

/// The ids seen so far over all blocks, to find one in two blocks: a
/// bitmap of `input_triangles` bits when the file is at least that big
/// (a file of n triangles has 48·n bytes of them), else the (id, block)
/// pairs, sorted at the end. Either way memory stays within the file's
/// length (and the bitmap within 512 MiB).
enum IdSet {
    Bits(Vec<u64>),
    Pairs(Vec<(u32, u32)>),
}

impl IdSet {
    fn new(input_triangles: u64, file_len: u64) -> IdSet {
        if input_triangles.div_ceil(8) <= file_len {
            IdSet::Bits(vec![0; input_triangles.div_ceil(64) as usize])
        } else {
            IdSet::Pairs(Vec::new())
        }
    }

    /// Adds block `b`'s distinct ids (each below input_triangles, as
    /// `read_block` checked); returns one seen before, if any.
    fn insert(&mut self, b: u32, ids: &[u32]) -> Option<u32> {
        match self {
            IdSet::Bits(bits) => {
                for &id in ids {
                    let (w, m) = (id as usize / 64, 1u64 << (id % 64));
                    if bits[w] & m != 0 {
                        return Some(id);
                    }
                    bits[w] |= m;
                }
                None
            }
            IdSet::Pairs(p) => {
                p.extend(ids.iter().map(|&id| (id, b)));
                None
            }
        }
    }

    /// An id in two blocks `(id, earlier block, later block)`, if any.
    fn finish(self) -> Option<(u32, u32, u32)> {
        match self {
            IdSet::Bits(_) => None,
            IdSet::Pairs(mut p) => {
                p.sort_unstable();
                p.windows(2).find(|w| w[0].0 == w[1].0).map(|w| (w[0].0, w[0].1, w[1].1))
            }
        }
    }
}
