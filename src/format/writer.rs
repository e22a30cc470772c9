//! Streaming, atomic `.mlbvh` writer.

use super::{ALIGN, BlockEntry, Header, MAGIC, VERSION, checksum};
use crate::bvh::{Aabb, BlockTriangle, Node};
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Writes a `.mlbvh` file: blocks first, as they are built, then
/// [`Writer::finish`] with the top-level tree. Until `finish` returns, the
/// data lives in a temporary file beside the target, removed on error or
/// drop.
pub struct Writer {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    pos: u64,
    entries: Vec<BlockEntry>,
    references: u64,
}

impl Writer {
    /// Starts writing `path` (through `path.tmp-PID`).
    pub fn create(path: impl AsRef<Path>) -> Result<Writer> {
        let path = path.as_ref().to_path_buf();
        let name = path.file_name().ok_or_else(|| Error::io(&path, std::io::Error::other("not a file path")))?;
        let tmp = path.with_file_name(format!("{}.tmp-{}", name.to_string_lossy(), std::process::id()));
        let file = File::create(&tmp).map_err(|e| Error::io(&path, e))?;
        let mut w = Writer { path, tmp, out: Some(BufWriter::with_capacity(4 << 20, file)), pos: 0, entries: Vec::new(), references: 0 };
        w.write(&[0u8; ALIGN as usize])?;
        Ok(w)
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let out = self.out.as_mut().expect("writer is open until finish");
        out.write_all(bytes).map_err(|e| Error::io(&self.tmp, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Appends one block's tree; blocks are numbered in the order written.
    pub fn add_block(&mut self, nodes: &[Node], tris: &[BlockTriangle]) -> Result<u32> {
        let offset = self.pos;
        let nb = bytemuck::cast_slice::<Node, u8>(nodes);
        let tb = bytemuck::cast_slice::<BlockTriangle, u8>(tris);
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        h.update(nb);
        h.update(tb);
        self.write(nb)?;
        self.write(tb)?;
        let len = (nb.len() + tb.len()) as u64;
        let pad = offset + len.next_multiple_of(ALIGN) - self.pos;
        self.write(&vec![0u8; pad as usize])?;
        let mut ids: Vec<u32> = tris.iter().map(|t| t.id).collect();
        ids.sort_unstable();
        ids.dedup();
        let root = nodes.first().map_or(Aabb::EMPTY, |n| n.aabb());
        self.entries.push(BlockEntry {
            offset,
            length: len,
            triangles: ids.len() as u32,
            references: tris.len() as u32,
            nodes: nodes.len() as u32,
            depth: depth(nodes),
            min: root.min.to_array(),
            max: root.max.to_array(),
            checksum: h.digest(),
        });
        self.references += tris.len() as u64;
        Ok(self.entries.len() as u32 - 1)
    }

    /// Block table entries written so far.
    pub fn entries(&self) -> &[BlockEntry] {
        &self.entries
    }

    /// Writes the top-level tree, the table and the header, fsyncs and
    /// renames the file into place. `header` supplies the counts and
    /// options; offsets, checksums and block counts are filled in here.
    pub fn finish(mut self, top: &[Node], mut header: Header) -> Result<u64> {
        let top_offset = self.pos;
        let top_bytes = bytemuck::cast_slice::<Node, u8>(top).to_vec();
        self.write(&top_bytes)?;
        let table_offset = self.pos;
        let table = bytemuck::cast_slice::<BlockEntry, u8>(&self.entries).to_vec();
        self.write(&table)?;
        header.magic = MAGIC;
        header.version = VERSION;
        header.blocks = self.entries.len() as u32;
        header.top_nodes = top.len() as u32;
        header.references = self.references;
        header.top_offset = top_offset;
        header.table_offset = table_offset;
        header.file_len = self.pos;
        header.top_checksum = checksum(&top_bytes);
        header.table_checksum = checksum(&table);
        header.checksum = header.compute_checksum();
        let mut out = self.out.take().expect("writer is open until finish");
        let io = |e| Error::io(&self.tmp, e);
        out.flush().map_err(io)?;
        let mut file = out.into_inner().map_err(|e| io(e.into_error()))?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        file.write_all(bytemuck::bytes_of(&header)).map_err(io)?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        // The rename itself is durable once the folder is synced.
        if let Some(d) = self.path.parent().filter(|d| !d.as_os_str().is_empty()).and_then(|d| File::open(d).ok()) {
            let _ = d.sync_all();
        }
        Ok(header.file_len)
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        if self.out.is_some() || self.tmp.exists() {
            drop(self.out.take());
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Depth of the deepest leaf (root = 0); 0 for an empty tree.
pub(crate) fn depth(nodes: &[Node]) -> u32 {
    let mut best = 0;
    let mut stack = vec![(0usize, 0u32)];
    while let Some((i, d)) = stack.pop() {
        let Some(n) = nodes.get(i) else { continue };
        best = best.max(d);
        if !n.is_leaf() {
            stack.extend([(n.first as usize, d + 1), (n.first as usize + 1, d + 1)]);
        }
    }
    best
}
