//! A `.mlbvh` taken apart so a test can change any field and put it back
//! with every checksum recomputed: a hostile file, not a damaged one.
#![allow(dead_code)]

use mlbvh::bvh::{BlockTriangle, Node};
use mlbvh::format::{BlockEntry, Header, checksum};

/// Bytes of the header, a top node and a table entry on disk.
const HEADER: usize = size_of::<Header>();
const NODE: usize = size_of::<Node>();
const ENTRY: usize = size_of::<BlockEntry>();

pub struct Parts {
    pub bytes: Vec<u8>,
    pub header: Header,
    pub top: Vec<Node>,
    pub table: Vec<BlockEntry>,
}

impl Parts {
    /// Takes apart a sound file (as the builder wrote it).
    pub fn of(bytes: &[u8]) -> Parts {
        let header: Header = bytemuck::pod_read_unaligned(&bytes[..HEADER]);
        let top_end = HEADER + NODE * header.top_nodes as usize;
        let top = bytemuck::pod_collect_to_vec(&bytes[HEADER..top_end]);
        let table = bytemuck::pod_collect_to_vec(&bytes[top_end..top_end + ENTRY * header.blocks as usize]);
        Parts { bytes: bytes.to_vec(), header, top, table }
    }

    /// Block `i`'s nodes and triangles as stored.
    pub fn block(&self, i: usize) -> (Vec<Node>, Vec<BlockTriangle>) {
        let e = self.table[i];
        let s = e.offset as usize;
        let split = s + NODE * e.nodes as usize;
        let end = s + e.length as usize;
        (
            bytemuck::pod_collect_to_vec(&self.bytes[s..split]),
            bytemuck::pod_collect_to_vec(&self.bytes[split..end]),
        )
    }

    /// Writes block `i` back in place (same sizes as stored).
    pub fn set_block(&mut self, i: usize, nodes: &[Node], tris: &[BlockTriangle]) {
        let e = self.table[i];
        let mut b = bytemuck::cast_slice::<Node, u8>(nodes).to_vec();
        b.extend_from_slice(bytemuck::cast_slice::<BlockTriangle, u8>(tris));
        assert_eq!(b.len() as u64, e.length, "set_block keeps the block's size");
        self.bytes[e.offset as usize..(e.offset + e.length) as usize].copy_from_slice(&b);
    }

    /// Changes block `i`'s nodes and triangles with `f`, in place.
    pub fn edit_block(&mut self, i: usize, f: impl FnOnce(&mut Vec<Node>, &mut Vec<BlockTriangle>)) {
        let (mut n, mut t) = self.block(i);
        f(&mut n, &mut t);
        self.set_block(i, &n, &t);
    }

    /// The file with the top tree, table and header written back and every
    /// checksum (blocks, top tree, table, header) recomputed.
    pub fn bytes(&self) -> Vec<u8> {
        let mut out = self.bytes.clone();
        let mut table = self.table.clone();
        for e in &mut table {
            let (s, end) = (e.offset as usize, e.offset.saturating_add(e.length) as usize);
            if end <= out.len() && s <= end {
                e.checksum = checksum(&out[s..end]);
            }
        }
        let mut h = self.header;
        let top_bytes = bytemuck::cast_slice::<Node, u8>(&self.top);
        let table_bytes = bytemuck::cast_slice::<BlockEntry, u8>(&table);
        h.top_checksum = checksum(top_bytes);
        h.table_checksum = checksum(table_bytes);
        h.checksum = h.compute_checksum();
        let top_end = HEADER + top_bytes.len();
        if out.len() >= top_end + table_bytes.len() {
            out[HEADER..top_end].copy_from_slice(top_bytes);
            out[top_end..top_end + table_bytes.len()].copy_from_slice(table_bytes);
        }
        out[..HEADER].copy_from_slice(bytemuck::bytes_of(&h));
        out
    }
}

/// Recomputes every checksum of `bytes` in place, whatever its header and
/// table say (regions past the end are left alone): block sections, then
/// the table, the top tree and the header.
pub fn rechecksum(bytes: &mut [u8]) {
    if bytes.len() < HEADER {
        return;
    }
    let mut h: Header = bytemuck::pod_read_unaligned(&bytes[..HEADER]);
    let region = |off: u64, len: u64, total: usize| -> Option<(usize, usize)> {
        let end = off.checked_add(len)?;
        (end <= total as u64).then_some((off as usize, end as usize))
    };
    let top = region(h.top_offset, h.top_nodes as u64 * NODE as u64, bytes.len());
    let table = region(h.table_offset, h.blocks as u64 * ENTRY as u64, bytes.len());
    if let Some((s, e)) = table {
        for k in (s..e).step_by(ENTRY) {
            let mut entry: BlockEntry = bytemuck::pod_read_unaligned(&bytes[k..k + ENTRY]);
            if let Some((a, b)) = region(entry.offset, entry.length, bytes.len()) {
                entry.checksum = checksum(&bytes[a..b]);
                bytes[k..k + ENTRY].copy_from_slice(bytemuck::bytes_of(&entry));
            }
        }
        h.table_checksum = checksum(&bytes[s..e]);
    }
    if let Some((s, e)) = top {
        h.top_checksum = checksum(&bytes[s..e]);
    }
    h.checksum = h.compute_checksum();
    bytes[..HEADER].copy_from_slice(bytemuck::bytes_of(&h));
}
