//! Streaming, atomic `.mlbvh` writer.

use super::{ALIGN, BlockEntry, Header, MAGIC, VERSION, checksum};
use crate::bvh::{Aabb, BlockTriangle, Node};
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Writes a `.mlbvh` file: [`Writer::reserve`] room for the header, the
/// top-level tree and the block table (their sizes follow from the block
/// count), then the blocks as they are built, then [`Writer::finish`]
/// fills in the reserved part. Until `finish` returns, the data lives in a
/// temporary file beside the target, removed on error or drop.
pub struct Writer {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    pos: u64,
    blocks: Option<u32>,
    entries: Vec<BlockEntry>,
    references: u64,
}

/// Nodes of the top-level tree over `blocks` blocks.
pub fn top_nodes(blocks: u32) -> u64 {
    (2 * blocks as u64).saturating_sub(1)
}

/// Where block sections start in a file of `blocks` blocks: after the
/// header, the top-level tree and the table, on a 4 KiB boundary.
pub fn blocks_start(blocks: u32) -> u64 {
    (256 + 32 * top_nodes(blocks) + 64 * blocks as u64).next_multiple_of(ALIGN)
}

impl Writer {
    /// Starts writing `path` (through `path.tmp-PID`).
    pub fn create(path: impl AsRef<Path>) -> Result<Writer> {
        let path = path.as_ref().to_path_buf();
        let name = path.file_name().ok_or_else(|| Error::io(&path, std::io::Error::other("not a file path")))?;
        let tmp = path.with_file_name(format!("{}.tmp-{}", name.to_string_lossy(), std::process::id()));
        let file = File::create(&tmp).map_err(|e| Error::io(&path, e))?;
        Ok(Writer { path, tmp, out: Some(BufWriter::with_capacity(4 << 20, file)), pos: 0, blocks: None, entries: Vec::new(), references: 0 })
    }

    /// Reserves the header, top-level tree and table for `blocks` blocks;
    /// call once, before the first [`Writer::add_block`].
    pub fn reserve(&mut self, blocks: u32) -> Result<()> {
        assert!(self.blocks.is_none() && self.pos == 0, "reserve is called once, first");
        self.blocks = Some(blocks);
        self.write(&vec![0u8; blocks_start(blocks) as usize])
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let out = self.out.as_mut().expect("writer is open until finish");
        out.write_all(bytes).map_err(|e| Error::io(&self.tmp, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Appends one block's tree; blocks are numbered in the order written.
    pub fn add_block(&mut self, nodes: &[Node], tris: &[BlockTriangle]) -> Result<u32> {
        let reserved = self.blocks.expect("reserve comes before add_block");
        assert!((self.entries.len() as u32) < reserved, "more blocks than reserved");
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
            depth: crate::bvh::depth(nodes) as u32,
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
        let blocks = self.blocks.expect("reserve comes before finish");
        assert_eq!(self.entries.len() as u32, blocks, "every reserved block is written");
        assert_eq!(top.len() as u64, top_nodes(blocks), "one top-level leaf a block");
        let top_offset = 256u64;
        let top_bytes = bytemuck::cast_slice::<Node, u8>(top).to_vec();
        let table_offset = top_offset + top_bytes.len() as u64;
        let table = bytemuck::cast_slice::<BlockEntry, u8>(&self.entries).to_vec();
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
        file.write_all(&top_bytes).map_err(io)?;
        file.write_all(&table).map_err(io)?;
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
