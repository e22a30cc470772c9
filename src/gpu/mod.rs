//! The GPU side below every stage: device creation, budget accounting,
//! kernels (WGSL modules with declared bindings, addressed by the typed
//! handles of [`shaders`]), the registry of the layouts shared with WGSL
//! ([`layout`]), upload and readback, and the shared primitives [`scan`]
//! and [`sort`].
//!
//! Stage code never touches raw wgpu plumbing beyond
//! `GpuContext::dispatch`; every buffer comes from
//! `GpuContext::buffer_for` (sized by its element type, [`size`]),
//! `GpuContext::buffer` or `GpuContext::upload` and counts against the
//! [`Budget`].

pub mod budget;
mod context;
mod kernel;
pub mod layout;
pub mod scan;
pub mod shaders;
pub mod size;
pub mod sort;

pub use budget::{Budget, GpuBuffer};
pub use context::{GpuContext, GpuOptions, staging_bytes_for};
pub use kernel::{Binding, Kernel};
pub use shaders::{Entry, Shader};
pub use size::{UNUSED_SLOT_BYTES, bytes_of, checked_bytes_of};
