//! # mlbvh — an out-of-core multi-level BVH on wgpu compute
//!
//! mlbvh builds and traces a multi-level BVH (MLBVH) over triangle scenes
//! larger than GPU memory: the scene is sorted along a Morton curve, cut
//! into blocks that each fit a GPU memory budget, a tree is built per
//! block, and a top-level tree ties the blocks together (Liu & Wu 2016).
//!
//! Every stage is a WGSL compute pass (`shaders/`) with a CPU twin — the
//! same algorithm and data layout — which is both the test oracle and the
//! backend when no GPU exists. The stages, in the order the data flows:
//!
//! 1. [`builder::bounds`]: centroid bounds;
//! 2. [`builder::morton`]: 63-bit Morton codes;
//! 3. [`builder::sort`]: the stable radix sort ([`gpu::sort`]) in segments
//!    within the budget, merged on the host;
//! 4. [`builder::blocks`]: blocks at Morton-prefix boundaries within the
//!    budget, and [`builder::distribute`]: each block's triangles gathered;
//! 5. [`builder::sbvh`]: an SBVH per block (binned SAH with spatial splits);
//! 6. [`builder::top`]: the top-level LBVH over the block roots;
//! 7. [`builder::file`] and [`mod@format`]: the whole build streamed into a `.mlbvh`;
//! 8. [`trace`]: the two-phase tracer ([`trace::Tracer`]) with its block
//!    paging, on the GPU or the CPU.
//!
//! A run's [`Device`] ([`device`]) carries its one GPU memory budget: the
//! GPU context charges every buffer to it, and blocks are sized for it on
//! either backend ([`Device::budget`]).
//!
//! ```
//! use mlbvh::{Backend, Device};
//! use mlbvh::builder::{block_scene, BlockOptions};
//! use mlbvh::GpuOptions;
//! use glam::Vec3;
//!
//! let mut b = mlbvh::SceneBuilder::new();
//! for i in 0..1000 {
//!     let p = Vec3::new(i as f32, 0.0, 0.0);
//!     b.push(p, p + Vec3::Y, p + Vec3::Z)?;
//! }
//! let scene = b.finish()?;
//! // `Backend::Auto` picks the GPU if there is one; the budget (here the
//! // default, 256 MiB) sizes the blocks on either.
//! let (device, notice) = Device::open(Backend::Cpu, GpuOptions::default())?;
//! let blocked = block_scene(&device, &scene, &BlockOptions::default())?;
//! assert_eq!(blocked.ids.len(), 1000);
//! println!("{} blocks, digest {:016x}", blocked.blocks().len(), blocked.digest());
//! # let _ = notice;
//! # Ok::<(), mlbvh::Error>(())
//! ```

pub mod builder;
pub mod bvh;
pub mod device;
pub mod error;
pub mod format;
pub mod gpu;
pub mod progress;
pub mod scene;
pub mod trace;

pub use device::{Backend, Device, require_gpu};
pub use error::{Error, Result};
pub use gpu::budget::{DEFAULT_BUDGET_BYTES, MIN_BUDGET_BYTES};
pub use gpu::{GpuContext, GpuOptions};
pub use progress::{NoProgress, Progress};
pub use scene::{DropStats, LoadOptions, Scene, SceneBuilder, Triangle, TriangleSource};
/// The wgpu this crate is built on, for callers that hand it their own device.
pub use wgpu;

/// The README's examples, compiled and run as doctests.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeDoctests;

/// docs/TRACING.md's example, compiled as a doctest.
#[cfg(doctest)]
#[doc = include_str!("../docs/TRACING.md")]
struct TracingDoctests;
