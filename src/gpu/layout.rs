//! Every struct that crosses the CPU↔GPU boundary, in one registry: its
//! WGSL name, the shaders that bind it, and the size and member offsets of
//! its Rust `#[repr(C)]` twin.
//!
//! The Rust types stay beside the code that fills or reads them; this file
//! only names them by path. Each entry is written with `layouts!`, which
//! takes every offset with `std::mem::offset_of!`: a member that the Rust
//! type does not have fails to compile. `tests/shaders.rs` reflects every
//! shader with naga and checks each entry against the WGSL struct (size,
//! member names in order, offsets, sizes, scalar kinds), and that every
//! struct a shader binds is registered here.
//!
//! Shared WGSL structs are declared once, in `shaders/layout.wgsl`; a
//! pass's own (its `Params`, ...) in its shader, next to a comment naming
//! the Rust twin.

use super::shaders::{BLOCKS, BOUNDS, MORTON, SBVH, SCAN, SORT, Shader, TOP, TRACE_BLOCK, TRACE_TOP};

/// The scalar a member is made of (a vector's, array's or atomic's element).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    U32,
    I32,
    F32,
}

/// A Rust type a layout member may have: a 4-byte scalar, or an array of
/// them (WGSL's vectors and arrays).
pub trait GpuScalar {
    const SCALAR: Scalar;
}
impl GpuScalar for u32 {
    const SCALAR: Scalar = Scalar::U32;
}
impl GpuScalar for i32 {
    const SCALAR: Scalar = Scalar::I32;
}
impl GpuScalar for f32 {
    const SCALAR: Scalar = Scalar::F32;
}
impl<T: GpuScalar, const N: usize> GpuScalar for [T; N] {
    const SCALAR: Scalar = T::SCALAR;
}

/// One member of a [`Layout`], as the Rust type has it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Member {
    /// The WGSL member's name.
    pub name: &'static str,
    /// Byte offset in the Rust type.
    pub offset: usize,
    /// Bytes of the Rust field (of the element, for `name = field[i]`;
    /// the stride, for a runtime-sized array).
    pub size: usize,
    /// `None` for a runtime-sized array of a struct, which has its own
    /// entry.
    pub scalar: Option<Scalar>,
}

impl Member {
    /// The member `name` at `offset`, of the type `field` returns (the
    /// function is never called: it only names the field's type).
    pub const fn of<S, T: GpuScalar>(name: &'static str, offset: usize, _field: fn(&S) -> &T) -> Member {
        Member { name, offset, size: size_of::<T>(), scalar: Some(T::SCALAR) }
    }

    /// The member `name`, element `index` of the Rust array at `offset`
    /// (one WGSL scalar per element of a Rust padding array: a uniform
    /// block cannot hold a `array<u32, N>`).
    pub const fn element<S, T: GpuScalar>(
        name: &'static str,
        offset: usize,
        index: usize,
        _element: fn(&S) -> &T,
    ) -> Member {
        Member {
            name,
            offset: offset + index * size_of::<T>(),
            size: size_of::<T>(),
            scalar: Some(T::SCALAR),
        }
    }

    /// The member `name`, a WGSL runtime-sized array of the registered
    /// struct `E` that ends the struct: in Rust a `[E; 0]` field at
    /// `offset` that only places it, the elements following the value in
    /// its buffer.
    pub const fn runtime_array<S, E>(name: &'static str, offset: usize, _field: fn(&S) -> &[E; 0]) -> Member {
        Member { name, offset, size: size_of::<E>(), scalar: None }
    }
}

/// A WGSL struct and its Rust twin.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    /// The struct's name in WGSL.
    pub wgsl: &'static str,
    /// The Rust type's path, for messages.
    pub rust: &'static str,
    /// Every shader that binds it (directly or inside a bound struct), or
    /// for an unbound layout, that declares it.
    pub shaders: &'static [Shader],
    /// Whether the shaders bind the struct. An unbound one is written (or
    /// read) member by member at fixed positions of a `u32` array, the
    /// struct naming those values in their order.
    pub bound: bool,
    /// `size_of` the Rust type: for a struct ending in a runtime-sized
    /// array, the part before it.
    pub size: usize,
    /// The WGSL members in order, each with its Rust offset.
    pub members: &'static [Member],
}

/// `"WgslName" in [SHADER, ...] => RustType { member, ..., wgsl_name = rust_array[i], last: [Element] }`:
/// one [`Layout`] each, into [`ALL`]; `in [...] unbound` for one that is
/// not bound ([`Layout::bound`]); `last: [Element]` for a runtime-sized
/// array member ([`Member::runtime_array`]).
macro_rules! layouts {
    (@bound) => { true };
    (@bound unbound) => { false };
    (@member $ty:ty, $m:ident) => {
        Member::of(stringify!($m), std::mem::offset_of!($ty, $m), |s: &$ty| &s.$m)
    };
    (@member $ty:ty, $m:ident, $f:ident, $i:literal) => {
        Member::element(stringify!($m), std::mem::offset_of!($ty, $f), $i, |s: &$ty| &s.$f[$i])
    };
    (@member $ty:ty, $m:ident; $el:ty) => {
        Member::runtime_array::<$ty, $el>(stringify!($m), std::mem::offset_of!($ty, $m), |s: &$ty| &s.$m)
    };
    ($($wgsl:literal in [$($sh:ident),* $(,)?] $($unbound:ident)? => $ty:ty {
        $($m:ident $(= $f:ident [$i:literal])? $(: [$el:ty])?),* $(,)?
    })*) => {
        /// Every struct that crosses the CPU↔GPU boundary.
        pub const ALL: &[Layout] = &[$(Layout {
            wgsl: $wgsl,
            rust: stringify!($ty),
            shaders: &[$($sh),*],
            bound: layouts!(@bound $($unbound)?),
            size: size_of::<$ty>(),
            members: &[$(layouts!(@member $ty, $m $(, $f, $i)? $(; $el)?)),*],
        }),*];
    };
}

layouts! {
    // Shared, in shaders/layout.wgsl.
    "Node" in [TOP, SBVH, TRACE_BLOCK] => crate::bvh::Node { min, first, max, count }
    "BlockTriangle" in [TRACE_BLOCK] => crate::bvh::BlockTriangle { v0, id, v1, _pad1, v2, _pad2 }
    "Ray" in [TRACE_TOP, TRACE_BLOCK] => crate::trace::Ray { origin, tmin, dir, tmax }
    "Hit" in [TRACE_BLOCK] => crate::trace::Hit { t, tri, u, v }
    "GpuBox" in [BOUNDS, TOP] => crate::builder::bounds::GpuBox { min, max }

    // One pass's own, in its shader.
    "Params" in [BOUNDS] => crate::builder::bounds::Params { count, groups, _pad0 = _pad[0], _pad1 = _pad[1] }
    "Params" in [MORTON] => crate::builder::morton::Params { count, dst_offset, pre, _pad, lo, scale, hi }
    "Params" in [SCAN] => super::scan::Params { n, add_offsets, offset, _pad }
    "Params" in [SORT] => super::sort::Params { n, shift, tiles, _pad }
    "Params" in [BLOCKS] => crate::builder::blocks::Params { n, level, base, _pad }
    "Boundary" in [BLOCKS] => crate::builder::blocks::Boundary { start, prefix }
    "Params" in [TOP] => crate::builder::top::Params {
        n, _pad0 = _pad[0], _pad1 = _pad[1], _pad2 = _pad[2], lo, scale, pre,
        _pad3 = _pad2[0], _pad4 = _pad2[1], _pad5 = _pad2[2],
    }
    "Params" in [SBVH] => crate::builder::sbvh::GpuParams {
        n_tasks, n_refs, ref_in, ref_out, task_in, task_out, leaf_base, node_base,
        total_refs, max_refs, max_leaf, bins, sbins, min_overlap, spatial_allowed, area_scale,
    }
    "Ref" in [SBVH] => crate::builder::sbvh::GpuRef { min, tri, max, task }
    "Task" in [SBVH] => crate::builder::sbvh::GpuTask { start, count, node, _pad }
    "Decision" in [SBVH] => crate::builder::sbvh::GpuDecision {
        bmin, mode, bmax, count, cmin, o_axis, o_scale, o_bin, o_cost, o_valid,
        s_lmin, s_axis, s_lmax, s_valid, s_rmin, s_nl, s_rmax, s_nr, s_plane, s_cost, nl, nr,
    }
    "Ctrl" in [SBVH] unbound => crate::builder::sbvh::GpuCtrl {
        params, max_wg, level, failed, over, scan_depth, args, scans,
    }
    "Offsets" in [SBVH] unbound => crate::builder::sbvh::LevelTotals { out, leaf, split }
    "Params" in [TRACE_TOP] => crate::trace::top::TopParams { n_rays, n_top, n_blocks, _pad }
    "TopThread" in [TRACE_TOP] => crate::trace::TopThread { min, escape, max, block }
    "TopCounts" in [TRACE_TOP] => crate::trace::top::TopCounts { invalid, most, blocks: [crate::trace::top::BlockTally] }
    "BlockTally" in [TRACE_TOP] => crate::trace::top::BlockTally { records, near }
    "Params" in [TRACE_BLOCK] => crate::trace::block::BlockParams { start, len, any_hit, _pad }
    "Counters" in [TRACE_BLOCK] => crate::trace::block::BlockCounters { skipped, overflows, hits, _pad }
}

/// The registered layout of the WGSL struct `wgsl` in `shader`.
pub fn find(shader: &Shader, wgsl: &str) -> Option<&'static Layout> {
    ALL.iter().find(|l| l.wgsl == wgsl && l.shaders.iter().any(|s| s.name == shader.name))
}
