//! The `.mlbvh` file, version 2 (specified in `docs/FORMAT.md`): a header,
//! the top-level tree, the block table, then each block's tree as one
//! 4 KiB-aligned self-contained section, all checksummed (XXH3-64).
//!
//! [`Writer`] streams blocks out as they are built and commits the file
//! atomically; [`MlbvhFile`] validates header, table and top tree on open
//! and loads any block on demand, checking its checksum and its tree
//! ([`check_block`]); [`MlbvhFile::verify`] checks everything else.

mod reader;
mod verify;
mod writer;

pub use reader::{BlockData, MlbvhFile, check_block};
pub use writer::{
    AtomicFile, Writer, blocks_start, check_output, is_temporary_of, remove_stale_temporaries,
    remove_temporaries, same_file, top_nodes,
};

use crate::bvh::{Node, SahSums};

pub const MAGIC: [u8; 8] = *b"MLBVH\0\r\n";
/// The version this crate writes. Version 2 lets a block of a split
/// budget above 1 hold at least 256 duplicates however small it is (see
/// `docs/FORMAT.md`); the layout is version 1's.
pub const VERSION: u32 = 2;
/// The oldest version this crate reads (and verifies by its own rules).
pub const MIN_VERSION: u32 = 1;
/// Block sections start on this boundary.
pub const ALIGN: u64 = 4096;
/// Header flag: references were duplicated by spatial splits.
pub const FLAG_SPATIAL_SPLITS: u32 = 1;

/// The file header (256 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Header {
    pub magic: [u8; 8],
    pub version: u32,
    pub flags: u32,
    pub input_triangles: u64,
    pub triangles: u64,
    pub references: u64,
    pub blocks: u32,
    pub top_nodes: u32,
    pub scene_min: [f32; 3],
    pub scene_max: [f32; 3],
    pub top_offset: u64,
    pub table_offset: u64,
    pub file_len: u64,
    pub top_checksum: u64,
    pub table_checksum: u64,
    pub sah: f64,
    pub leaf_size: u32,
    pub split_budget: f32,
    pub gpu_budget: u64,
    pub reserved: [u8; 112],
    pub checksum: u64,
}
const _: () = assert!(std::mem::size_of::<Header>() == 256);

impl Header {
    /// XXH3 of the header bytes before the checksum field.
    pub fn compute_checksum(&self) -> u64 {
        checksum(&bytemuck::bytes_of(self)[..248])
    }
}

/// One block table entry (64 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BlockEntry {
    pub offset: u64,
    pub length: u64,
    pub triangles: u32,
    pub references: u32,
    pub nodes: u32,
    /// Depth of the block's deepest leaf (root = 0).
    pub depth: u32,
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub checksum: u64,
}
const _: () = assert!(std::mem::size_of::<BlockEntry>() == 64);

/// What kind of file `m` describes, for messages: "a folder", "a symbolic
/// link", "a FIFO", "a device", "a socket", "a regular file", or "not a
/// regular file".
pub(crate) fn file_kind(m: &std::fs::Metadata) -> &'static str {
    let t = m.file_type();
    if t.is_file() {
        return "a regular file";
    }
    if t.is_dir() {
        return "a folder";
    }
    if t.is_symlink() {
        return "a symbolic link";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() || t.is_block_device() {
            return "a device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

/// The folder a file path is in: its parent, or `.` for a bare name.
fn folder_of(path: &std::path::Path) -> &std::path::Path {
    path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."))
}

/// The checksum used throughout the format.
pub fn checksum(bytes: &[u8]) -> u64 {
    xxhash_rust::xxh3::xxh3_64(bytes)
}

/// SAH of a whole MLBVH (see `docs/FORMAT.md`): top-level inner nodes and
/// every block's nodes, over the top root's area. `blocks` holds each
/// block's sums from [`crate::bvh::sah_sums`].
pub fn mlbvh_sah(top: &[Node], blocks: &[SahSums]) -> f64 {
    let Some(root) = top.first() else { return 0.0 };
    let a = crate::bvh::half_area_f64(&root.aabb());
    let top_inner: f64 =
        top.iter().filter(|n| !n.is_leaf()).map(|n| crate::bvh::half_area_f64(&n.aabb())).sum();
    let (inner, leaf) = blocks.iter().fold((0.0, 0.0), |(i, l), b| (i + b.inner, l + b.leaf));
    if a > 0.0 { (top_inner + inner + leaf) / a } else { 0.0 }
}
