//! Opening and validating `.mlbvh` files; blocks load on demand.

use super::{ALIGN, BlockEntry, Header, MAGIC, VERSION, checksum};
use crate::bvh::{BlockTriangle, Node};
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One block as it lies in the file: nodes, then triangles in leaf order.
#[derive(Clone, Debug, PartialEq)]
pub struct BlockData {
    pub nodes: Vec<Node>,
    pub tris: Vec<BlockTriangle>,
}

/// An opened `.mlbvh` file: header, top-level tree and block table are
/// checked on open; blocks are read (one read each) and checked on demand.
///
/// ```no_run
/// let f = mlbvh::format::MlbvhFile::open("dragon.mlbvh")?;
/// println!("{} blocks, SAH {:.1}", f.header().blocks, f.header().sah);
/// let b = f.read_block(0)?;
/// println!("block 0: {} nodes", b.nodes.len());
/// # Ok::<(), mlbvh::Error>(())
/// ```
#[derive(Debug)]
pub struct MlbvhFile {
    path: PathBuf,
    file: Mutex<File>,
    header: Header,
    top: Vec<Node>,
    table: Vec<BlockEntry>,
    /// Actual length; shorter than the header's when the file was cut.
    len: u64,
}

impl MlbvhFile {
    pub fn open(path: impl AsRef<Path>) -> Result<MlbvhFile> {
        let path = path.as_ref().to_path_buf();
        let bad = |what: String| Error::Format { path: path.clone(), what };
        let mut file = File::open(&path).map_err(|e| Error::io(&path, e))?;
        let len = file.metadata().map_err(|e| Error::io(&path, e))?.len();
        let mut hb = [0u8; 256];
        if len < 256 {
            return Err(bad(format!("file is {len} bytes, shorter than a header")));
        }
        file.read_exact(&mut hb).map_err(|e| Error::io(&path, e))?;
        let header: Header = bytemuck::pod_read_unaligned(&hb);
        if header.magic != MAGIC {
            return Err(bad("not an .mlbvh file (bad magic)".into()));
        }
        if header.version != VERSION {
            return Err(bad(format!("format version {} is not supported (this reader knows {VERSION})", header.version)));
        }
        if header.compute_checksum() != header.checksum {
            return Err(bad("header checksum mismatch".into()));
        }
        if len > header.file_len {
            return Err(bad(format!("file is {len} bytes but its header says {} (extended)", header.file_len)));
        }
        let top_len = header.top_nodes as u64 * 32;
        let table_len = header.blocks as u64 * 64;
        if header.top_offset != 256
            || header.top_nodes as u64 != super::top_nodes(header.blocks)
            || header.top_offset + top_len != header.table_offset
        {
            return Err(bad("section offsets are inconsistent".into()));
        }
        let first_block = super::blocks_start(header.blocks);
        if len < header.table_offset + table_len {
            return Err(bad(format!("truncated to {len} bytes, inside the top-level tree or block table")));
        }
        let mut read = |off: u64, n: u64| -> Result<Vec<u8>> {
            let mut v = vec![0u8; n as usize];
            file.seek(SeekFrom::Start(off)).map_err(|e| Error::io(&path, e))?;
            file.read_exact(&mut v).map_err(|e| Error::io(&path, e))?;
            Ok(v)
        };
        let top_bytes = read(header.top_offset, top_len)?;
        if checksum(&top_bytes) != header.top_checksum {
            return Err(bad("top-level tree checksum mismatch".into()));
        }
        let table_bytes = read(header.table_offset, table_len)?;
        if checksum(&table_bytes) != header.table_checksum {
            return Err(bad("block table checksum mismatch".into()));
        }
        let top: Vec<Node> = bytemuck::pod_collect_to_vec(&top_bytes);
        let table: Vec<BlockEntry> = bytemuck::pod_collect_to_vec(&table_bytes);
        for (i, e) in table.iter().enumerate() {
            let want = e.nodes as u64 * 32 + e.references as u64 * 48;
            if e.offset % ALIGN != 0 || e.offset < first_block || e.length != want || e.offset.saturating_add(e.length) > header.file_len {
                return Err(bad(format!("block table entry {i} is inconsistent")));
            }
        }
        check_top(&top, header.blocks).map_err(bad)?;
        Ok(MlbvhFile { path, file: Mutex::new(file), header, top, table, len })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn header(&self) -> &Header {
        &self.header
    }
    pub fn top(&self) -> &[Node] {
        &self.top
    }
    pub fn blocks(&self) -> &[BlockEntry] {
        &self.table
    }

    /// Reads block `i` with one read and checks its checksum.
    pub fn read_block(&self, i: u32) -> Result<BlockData> {
        let e = *self.table.get(i as usize).ok_or_else(|| Error::CorruptBlock {
            path: self.path.clone(),
            block: i,
            what: format!("no such block (the file has {})", self.table.len()),
        })?;
        let corrupt = |what: String| Error::CorruptBlock { path: self.path.clone(), block: i, what };
        if e.offset + e.length > self.len {
            return Err(corrupt(format!("truncated: its section ends at byte {} but the file has {}", e.offset + e.length, self.len)));
        }
        let mut bytes = vec![0u8; e.length as usize];
        {
            let mut f = self.file.lock().unwrap_or_else(|p| p.into_inner());
            f.seek(SeekFrom::Start(e.offset)).map_err(|x| corrupt(x.to_string()))?;
            f.read_exact(&mut bytes).map_err(|x| corrupt(format!("cannot read its {} bytes: {x}", e.length)))?;
        }
        if checksum(&bytes) != e.checksum {
            return Err(corrupt("checksum mismatch".into()));
        }
        let split = e.nodes as usize * 32;
        Ok(BlockData { nodes: bytemuck::pod_collect_to_vec(&bytes[..split]), tris: bytemuck::pod_collect_to_vec(&bytes[split..]) })
    }

    /// Reads and checks every block: checksum, tree structure, and that its
    /// root box matches the table; then that nothing is missing from the
    /// end. Returns the first problem found.
    pub fn verify(&self) -> Result<()> {
        for i in 0..self.table.len() as u32 {
            let b = self.read_block(i)?;
            let stats = crate::bvh::validate(&b.nodes, &b.tris, None)
                .map_err(|what| Error::CorruptBlock { path: self.path.clone(), block: i, what })?;
            let e = &self.table[i as usize];
            if b.nodes.first().is_some_and(|r| r.min != e.min || r.max != e.max)
                || stats.references != e.references as usize
                || stats.max_depth != e.depth as usize
            {
                return Err(Error::CorruptBlock { path: self.path.clone(), block: i, what: "does not match its table entry".into() });
            }
        }
        if self.len != self.header.file_len {
            return Err(Error::Format { path: self.path.clone(), what: format!("file is {} bytes but its header says {} (truncated)", self.len, self.header.file_len) });
        }
        Ok(())
    }
}

/// The top-level tree must be a tree over all blocks: every node reached
/// once from the root, every block in exactly one leaf.
fn check_top(top: &[Node], blocks: u32) -> std::result::Result<(), String> {
    if top.is_empty() {
        return if blocks == 0 { Ok(()) } else { Err("no top-level tree".into()) };
    }
    let mut seen = vec![false; top.len()];
    let mut block_seen = vec![false; blocks as usize];
    let mut stack = vec![0usize];
    while let Some(i) = stack.pop() {
        if std::mem::replace(&mut seen[i], true) {
            return Err(format!("top-level node {i} is reached twice"));
        }
        let n = &top[i];
        if n.is_leaf() {
            if n.count != 1 || n.first >= blocks || std::mem::replace(&mut block_seen[n.first as usize], true) {
                return Err(format!("top-level leaf {i} has a bad block link"));
            }
        } else {
            let c = n.first as usize;
            if c == 0 || c + 1 >= top.len() {
                return Err(format!("top-level node {i} has bad child links"));
            }
            stack.extend([c, c + 1]);
        }
    }
    if seen.iter().any(|s| !s) || block_seen.iter().any(|s| !s) {
        return Err("top-level tree does not cover every node and block".into());
    }
    Ok(())
}
