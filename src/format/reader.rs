//! Opening and validating `.mlbvh` files; blocks load on demand.

use super::{ALIGN, BlockEntry, Header, MAGIC, MIN_VERSION, VERSION, checksum};
use crate::bvh::{BlockTriangle, Node};
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{Cursor, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One block as it lies in the file: nodes, then triangles in leaf order.
#[derive(Clone, Debug, PartialEq)]
pub struct BlockData {
    pub nodes: Vec<Node>,
    pub tris: Vec<BlockTriangle>,
}

/// What an [`MlbvhFile`] reads from: a file, or anything that reads and
/// seeks (bytes in memory, for fuzzing).
trait Source: Read + Seek + Send {}
impl<T: Read + Seek + Send> Source for T {}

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
pub struct MlbvhFile {
    path: PathBuf,
    src: Mutex<Box<dyn Source>>,
    header: Header,
    top: Vec<Node>,
    table: Vec<BlockEntry>,
    /// Actual length; shorter than the header's when the file was cut.
    len: u64,
}

impl std::fmt::Debug for MlbvhFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MlbvhFile")
            .field("path", &self.path)
            .field("header", &self.header)
            .field("blocks", &self.table.len())
            .field("len", &self.len)
            .finish()
    }
}

impl MlbvhFile {
    /// Opens a `.mlbvh` file. Only regular files: a FIFO would block the
    /// open and a device has no length.
    pub fn open(path: impl AsRef<Path>) -> Result<MlbvhFile> {
        let path = path.as_ref().to_path_buf();
        let not_file = |m: &std::fs::Metadata| Error::Format {
            path: path.clone(),
            what: format!("not a regular file ({})", super::file_kind(m)),
        };
        let meta = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
        if !meta.is_file() {
            return Err(not_file(&meta));
        }
        let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
        // Again on what was opened: the path may have changed in between.
        let meta = file.metadata().map_err(|e| Error::io(&path, e))?;
        if !meta.is_file() {
            return Err(not_file(&meta));
        }
        Self::from_source(path, Box::new(file))
    }

    /// Opens a `.mlbvh` held in memory; `name` stands for its path in
    /// errors. For tests and fuzzing: every check of [`MlbvhFile::open`]
    /// applies.
    pub fn from_bytes(name: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<MlbvhFile> {
        Self::from_reader(name, Cursor::new(bytes))
    }

    /// Opens a `.mlbvh` from anything that reads and seeks; its length is
    /// where it seeks to at its end. `name` stands for its path in errors.
    pub fn from_reader(
        name: impl Into<PathBuf>,
        reader: impl Read + Seek + Send + 'static,
    ) -> Result<MlbvhFile> {
        Self::from_source(name.into(), Box::new(reader))
    }

    fn from_source(path: PathBuf, mut src: Box<dyn Source>) -> Result<MlbvhFile> {
        let bad = |what: String| Error::Format { path: path.clone(), what };
        let io = |e| Error::io(&path, e);
        let len = src.seek(SeekFrom::End(0)).map_err(io)?;
        let mut hb = [0u8; 256];
        if len < 256 {
            return Err(bad(format!("file is {len} bytes, shorter than a header")));
        }
        src.seek(SeekFrom::Start(0)).map_err(io)?;
        src.read_exact(&mut hb).map_err(io)?;
        let header: Header = bytemuck::pod_read_unaligned(&hb);
        if header.magic != MAGIC {
            return Err(bad("not an .mlbvh file (bad magic)".into()));
        }
        if !(MIN_VERSION..=VERSION).contains(&header.version) {
            return Err(bad(format!(
                "format version {} is not supported (this reader knows {MIN_VERSION} to {VERSION})",
                header.version
            )));
        }
        if header.compute_checksum() != header.checksum {
            return Err(bad("header checksum mismatch".into()));
        }
        if len > header.file_len {
            return Err(bad(format!(
                "file is {len} bytes but its header says {} (extended)",
                header.file_len
            )));
        }
        // A file always has a block: the builder refuses empty scenes, and
        // `2 × blocks − 1` top-level nodes needs one.
        if header.blocks == 0 {
            return Err(bad("header: blocks is 0 (a file has at least one block)".into()));
        }
        // blocks < 2^32: none of these sizes overflows u64.
        let top_len = header.top_nodes as u64 * 32;
        let table_len = header.blocks as u64 * 64;
        if header.top_offset != 256
            || header.top_nodes as u64 != super::top_nodes(header.blocks)
            || header.top_offset + top_len != header.table_offset
        {
            return Err(bad(format!(
                "section offsets are inconsistent (top_offset {}, top_nodes {}, table_offset {} for {} blocks)",
                header.top_offset, header.top_nodes, header.table_offset, header.blocks
            )));
        }
        let first_block = super::blocks_start(header.blocks);
        if header.file_len < first_block {
            return Err(bad(format!(
                "header: file_len {} ends before the first block at {first_block}",
                header.file_len
            )));
        }
        // Before reading (and allocating) the top tree and table: they must
        // lie within the bytes there are.
        if len < header.table_offset + table_len {
            return Err(bad(format!("truncated to {len} bytes, inside the top-level tree or block table")));
        }
        let mut read = |off: u64, n: u64| -> Result<Vec<u8>> {
            let mut v = vec![0u8; n as usize];
            src.seek(SeekFrom::Start(off)).map_err(io)?;
            src.read_exact(&mut v).map_err(io)?;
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
            let what = if e.offset % ALIGN != 0 || e.offset < first_block {
                format!(
                    "offset {} is not a 4 KiB boundary at or after the first block's {first_block}",
                    e.offset
                )
            } else if e.length != want {
                format!("length {} is not nodes × 32 + references × 48 = {want}", e.length)
            } else if e.nodes == 0 {
                "has no nodes".into()
            } else if e.depth >= e.nodes {
                // Tools read the depth without reading the block.
                format!("depth {} is not below its {} nodes", e.depth, e.nodes)
            } else if e.offset.checked_add(e.length).is_none_or(|end| end > header.file_len) {
                format!(
                    "section {}+{} ends past the header's file_len {}",
                    e.offset, e.length, header.file_len
                )
            } else {
                continue;
            };
            return Err(bad(format!("block table entry {i}: {what}")));
        }
        check_top(&top, header.blocks).map_err(bad)?;
        // Tools aim rays and cameras at the scene box without reading a
        // block: it must be the top root's box, and a box.
        let root = &top[0];
        if header.scene_min != root.min
            || header.scene_max != root.max
            || !crate::bvh::is_sound_box(&root.min, &root.max)
        {
            return Err(bad(format!(
                "header: scene box {:?}..{:?} is not the top-level root's box {:?}..{:?}, finite with min <= max",
                header.scene_min, header.scene_max, root.min, root.max
            )));
        }
        Ok(MlbvhFile { path, src: Mutex::new(src), header, top, table, len })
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
    /// Length of the file as it is; shorter than the header's `file_len`
    /// when it was cut (see [`MlbvhFile::check_complete`]).
    pub fn actual_len(&self) -> u64 {
        self.len
    }

    /// An error naming the first block a cut file lost, if it is shorter
    /// than its header says. [`MlbvhFile::open`] accepts such a file, so a
    /// tracer can still use the blocks it has and name the one it lacks.
    pub fn check_complete(&self) -> Result<()> {
        if self.len == self.header.file_len {
            return Ok(());
        }
        let n = self.table.len();
        let lost = match self.table.iter().position(|e| e.offset + e.length > self.len) {
            Some(b) if b + 1 == n => format!("its last block, {b}, is cut"),
            Some(b) => format!("blocks {b} to {} (of {n}) are cut or missing", n - 1),
            None => "the last block's padding is cut".into(),
        };
        Err(Error::Format {
            path: self.path.clone(),
            what: format!("truncated to {} of its {} bytes: {lost}", self.len, self.header.file_len),
        })
    }

    /// Reads `n` bytes at `off` (within the file's actual length).
    pub(super) fn read_at(&self, off: u64, n: u64) -> std::io::Result<Vec<u8>> {
        let mut bytes = vec![0u8; n as usize];
        let mut f = self.src.lock().unwrap_or_else(|p| p.into_inner());
        f.seek(SeekFrom::Start(off))?;
        f.read_exact(&mut bytes)?;
        Ok(bytes)
    }

    /// Reads block `i` with one read, checks its checksum, and checks its
    /// tree with [`check_block`], so that a tracer can walk it without
    /// bounds or cycle worries.
    pub fn read_block(&self, i: u32) -> Result<BlockData> {
        let e = *self.table.get(i as usize).ok_or_else(|| Error::CorruptBlock {
            path: self.path.clone(),
            block: i,
            what: format!("no such block (the file has {})", self.table.len()),
        })?;
        let corrupt = |what: String| Error::CorruptBlock { path: self.path.clone(), block: i, what };
        // open() checked offset + length against the header's file_len.
        let end = e.offset + e.length;
        if end > self.len {
            return Err(corrupt(format!(
                "truncated: its section ends at byte {end} but the file has {}",
                self.len
            )));
        }
        // Straight into the two typed buffers (one seek, one contiguous
        // range): no copy after the read. open() checked
        // length = nodes × 32 + references × 48, within the file.
        let mut b = BlockData {
            nodes: bytemuck::zeroed_vec(e.nodes as usize),
            tris: bytemuck::zeroed_vec(e.references as usize),
        };
        {
            let mut f = self.src.lock().unwrap_or_else(|p| p.into_inner());
            f.seek(SeekFrom::Start(e.offset))
                .and_then(|_| f.read_exact(bytemuck::cast_slice_mut(&mut b.nodes)))
                .and_then(|_| f.read_exact(bytemuck::cast_slice_mut(&mut b.tris)))
                .map_err(|x| corrupt(format!("cannot read its {} bytes: {x}", e.length)))?;
        }
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        h.update(bytemuck::cast_slice(&b.nodes));
        h.update(bytemuck::cast_slice(&b.tris));
        if h.digest() != e.checksum {
            return Err(corrupt("checksum mismatch".into()));
        }
        check_block(&b, &e, self.header.input_triangles).map_err(corrupt)?;
        Ok(b)
    }

    /// Checks everything the file says against everything else it says
    /// (see `docs/FORMAT.md`, "What verify checks"): header fields, the
    /// block table, the top-level tree, every block's tree and triangles,
    /// the SAH, and that nothing is missing from the end. Returns the
    /// first problem found.
    pub fn verify(&self) -> Result<()> {
        super::verify::verify(self)
    }
}

/// The checks a tracer relies on, run on every block read (one pass over
/// the nodes and one over the triangles): the node and reference counts
/// of the table entry; finite node boxes with min <= max; children at
/// `first`, `first + 1`, in range and never the root; every node reached
/// exactly once from the root (so no cycles); leaf ranges within the
/// block's triangles; the depth the table entry says (the GPU refuses
/// blocks by that depth before tracing); triangle ids below the header's
/// `input_triangles` and never `u32::MAX` (the miss marker). Geometry
/// (children inside parents, triangles inside leaves) is left to
/// [`MlbvhFile::verify`].
pub fn check_block(b: &BlockData, e: &BlockEntry, input_triangles: u64) -> std::result::Result<(), String> {
    let (nodes, tris) = (&b.nodes, &b.tris);
    if nodes.len() as u64 != e.nodes as u64 || tris.len() as u64 != e.references as u64 {
        return Err(format!(
            "{} nodes and {} references, but its table entry says {} and {}",
            nodes.len(),
            tris.len(),
            e.nodes,
            e.references
        ));
    }
    if nodes.is_empty() {
        return Err("has no nodes".into());
    }
    // Branch-free over all nodes first; the culprit is looked for only
    // when there is one.
    let box_ok = |n: &Node| crate::bvh::is_sound_box(&n.min, &n.max);
    if !nodes.iter().fold(true, |ok, n| ok & box_ok(n))
        && let Some((i, n)) = nodes.iter().enumerate().find(|(_, n)| !box_ok(n))
    {
        return Err(format!("node {i}: box {:?}..{:?} is not finite with min <= max", n.min, n.max));
    }
    // Depth first with an explicit stack; a node is marked when first
    // reached, so a second link to it (a cycle or a shared child) fails.
    let mut seen = vec![false; nodes.len()];
    seen[0] = true;
    let mut reached = 1usize;
    let mut depth = 0u32;
    let mut stack = vec![(0usize, 0u32)];
    while let Some((i, d)) = stack.pop() {
        let n = &nodes[i];
        depth = depth.max(d);
        if n.is_leaf() {
            let end = n.first as u64 + n.count as u64;
            if end > tris.len() as u64 {
                return Err(format!(
                    "node {i}: leaf triangles {}..{end} are past the block's {}",
                    n.first,
                    tris.len()
                ));
            }
        } else {
            let c = n.first as usize;
            if c == 0 || c + 1 >= nodes.len() {
                return Err(format!(
                    "node {i}: children {c}, {} are not in 1..{}",
                    c as u64 + 1,
                    nodes.len()
                ));
            }
            for k in [c, c + 1] {
                if std::mem::replace(&mut seen[k], true) {
                    return Err(format!("node {i}: child {k} is reached twice (a cycle or a shared child)"));
                }
                stack.push((k, d + 1));
            }
            reached += 2;
        }
    }
    if reached != nodes.len() {
        let k = seen.iter().position(|s| !s).unwrap_or(0);
        return Err(format!(
            "node {k} is unreachable from the root ({} of {} nodes are)",
            reached,
            nodes.len()
        ));
    }
    if depth != e.depth {
        return Err(format!("its tree is {depth} levels deep but its table entry says depth {}", e.depth));
    }
    // Ids below min(input_triangles, u32::MAX): u32::MAX marks a miss.
    let limit = input_triangles.min(u32::MAX as u64) as u32;
    if tris.iter().fold(false, |bad, t| bad | (t.id >= limit))
        && let Some((k, t)) = tris.iter().enumerate().find(|(_, t)| t.id >= limit)
    {
        return Err(format!(
            "triangle slot {k}: id {} is not below the header's input_triangles {input_triangles} (u32::MAX marks a miss)",
            t.id
        ));
    }
    Ok(())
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
            if n.count != 1 || n.first >= blocks || std::mem::replace(&mut block_seen[n.first as usize], true)
            {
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
