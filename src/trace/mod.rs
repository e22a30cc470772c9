//! Tracing rays through a `.mlbvh` file (paper §3): the two-phase
//! traversal, with a [`Tracer`] on the GPU (WGSL) or the CPU (the same
//! phases, and the oracle for the GPU's).
//!
//! 1. **Top-level pass:** every ray traverses the top-level tree and emits a
//!    [`Record`] `(ray, block, t_entry)` for each block box it enters.
//! 2. **Clustering:** records sorted by block (then ray), the paper's
//!    "beams": each block is loaded once per batch.
//! 3. **Block pass:** block by block (from a RAM cache with its own budget,
//!    every read checksum-verified), each record's ray traverses the
//!    block's tree. Blocks already on the GPU go first; the next block to
//!    read comes off the disk on an I/O thread while the current one is
//!    traced. Closest hit keeps the nearest t, triangle id and
//!    barycentrics; a record whose `t_entry` is beyond the ray's current
//!    hit is skipped and counted. Any hit stops a ray at its first hit and
//!    skips its remaining records.
//!
//! **Intersection:** the watertight test of Woop, Benthin and Wald (JCGT
//! 2013) in f32, without its f64 fallback on exact edge hits (a GPU may
//! lack f64): watertight up to those exact zeros, and identical on every
//! backend that rounds f32 the same way. It decides hit or miss and gives
//! the barycentrics; the distance comes from the triangle's plane, which
//! stays precise where the test's own sum cancels. Its products are taken
//! on values scaled by a power of two (exact), so tiny and huge scenes
//! stay watertight.
//!
//! **Traversal** is conservative: slab tests pad their far distance by
//! [`SLAB_PAD`] and a ray lying in a face's plane is inside it, so a box
//! that the exact ray touches always passes; from inside a closed mesh
//! every ray hits (`docs/TRACING.md`).

//!
//! **Layout**, one file a phase, each holding the phase on both backends:
//! `ray.rs` (the wire types), `ray_file.rs` (ray and hit files),
//! `intersect.rs` (slab and triangle tests), `top.rs` (phase 1),
//! `cluster.rs` (phase 2), `block.rs` (phase 3, one shape for every
//! backend), `paging.rs` (the RAM cache and the read-ahead walk),
//! `stats.rs`; `cpu.rs` and `gpu.rs` are the backends' batch loops and the
//! GPU's memory, `tracer.rs` the public [`Tracer`]; `generate.rs` (random
//! and camera rays) and `oracle.rs` (agreement with reference hits) serve
//! callers and tests.

pub(crate) mod block;
mod cluster;
mod cpu;
mod generate;
pub mod gpu;
mod intersect;
mod oracle;
mod paging;
mod ray;
mod ray_file;
mod source;
mod stats;
mod sweep;
pub(crate) mod top;
mod tracer;

pub use cluster::Record;
pub use generate::{CameraBasis, RandomRays, framing_eye, pinhole_rays, random_rays};
pub use intersect::{RaySlabs, RayTriangles, SLAB_PAD, TriHit, ray_box, ray_triangle, within};
pub use oracle::{RefHit, agreement};
pub use ray::{Hit, MAX_DIR, Query, Ray};
pub use ray_file::{RayReader, read_rays, write_hits};
pub use source::{RayIter, RaySource};
pub use stats::TraceStats;
pub use top::{TopThread, thread_top};
pub use tracer::{TraceOptions, Tracer};
