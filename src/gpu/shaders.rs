//! The WGSL sources, their bindings and entry points, declared once.
//!
//! Each pass lives in `shaders/<name>.wgsl`; shared code in
//! `common.wgsl` / `centroid.wgsl` / `morton_code.wgsl` / `layout.wgsl` is
//! pulled in by `#include "file"` lines, resolved here (a tiny
//! preprocessor, as vello does).
//!
//! Passes are addressed by typed handles: a [`Shader`] constant per file
//! ([`SBVH`], ...) and an [`Entry`] constant per entry point in the module
//! of the same name ([`sbvh::DECIDE`], ...). `tests/shaders.rs` reflects
//! every shader with naga and checks each handle, binding kind and slot
//! against it, and the layouts of [`super::layout`].

use super::kernel::Binding::{self, ReadOnly as R, ReadWrite as W, Uniform as U};

/// One pass shader: its file (`shaders/<name>.wgsl`), its bindings (slot =
/// position, all in group 0) and its entry points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shader {
    pub name: &'static str,
    pub bindings: &'static [Binding],
    pub entries: &'static [Entry],
}

/// One entry point of a [`Shader`]; `wg` sets the override constant `WG`
/// (one pipeline per variant, e.g. a narrow `decide`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Entry {
    /// The [`Shader::name`] of the file it is in.
    pub shader: &'static str,
    /// The WGSL function name.
    pub name: &'static str,
    pub wg: Option<u32>,
}

impl std::fmt::Display for Entry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}::{}", self.shader, self.name)?;
        match self.wg {
            Some(wg) => write!(f, "@{wg}"),
            None => Ok(()),
        }
    }
}

/// Declares each shader's [`Shader`] constant, a module of the same name
/// with its [`Entry`] constants, and [`ALL`].
macro_rules! shaders {
    (@wg) => { None };
    (@wg $wg:literal) => { Some($wg) };
    ($(
        $(#[$doc:meta])*
        $file:ident: $handle:ident [$($b:ident),* $(,)?] {
            $($entry:ident = $fn_name:literal $(@ $wg:literal)?),* $(,)?
        }
    )*) => {
        $(
            $(#[$doc])*
            pub const $handle: Shader = Shader {
                name: stringify!($file),
                bindings: &[$($b),*],
                entries: &[$($file::$entry),*],
            };

            #[doc = concat!("Entry points of `shaders/", stringify!($file), ".wgsl` ([`", stringify!($handle), "`]).")]
            pub mod $file {
                use super::Entry;
                $(
                    pub const $entry: Entry =
                        Entry { shader: stringify!($file), name: $fn_name, wg: shaders!(@wg $($wg)?) };
                )*
            }
        )*

        /// Every pass shader, for the kernel cache and the naga tests.
        pub const ALL: &[Shader] = &[$($handle),*];
    };
}

shaders! {
    /// Stage 1: centroid bounds (a min/max reduction).
    bounds: BOUNDS [U, R, W, W] { PARTIAL = "partial", FINISH = "finish" }
    /// Stage 2: Morton codes of the centroids.
    morton: MORTON [U, R, R, W, W] { MAIN = "main" }
    /// Exclusive prefix sum of u32 (`gpu::scan`).
    scan: SCAN [U, W, W] { REDUCE = "reduce", SCAN_BLOCKS = "scan_blocks" }
    /// Radix sort of (key, value) pairs (`gpu::sort`).
    sort: SORT [U, R, R, W, W, W] { HISTOGRAM = "histogram", SCATTER = "scatter" }
    /// Stage 4: block boundaries over the sorted codes.
    blocks: BLOCKS [U, R, W, W, W, W] { SPLIT_LEVELS = "split_levels", FLAG = "flag", COMPACT = "compact" }
    /// Stage 6: the top-level LBVH over the block boxes.
    top: TOP [U, R, W, W, W, W, W] { CODES = "codes", RADIX = "radix", REFIT = "refit", FINISH = "finish" }
    /// Tracer phase 1: rays against the top tree.
    trace_top: TRACE_TOP [U, R, R, W, W, W, W] { COUNT = "count", WRITE = "write" }
    /// Tracer phase 3: a beam of records through one block.
    trace_block: TRACE_BLOCK [U, R, R, R, R, R, W, W] {
        CLEAR = "clear",
        TALLY = "tally",
        INTERSECT = "intersect",
    }
    /// Stage 5: one block's SBVH, a tree level per round of passes.
    sbvh: SBVH [U, R, W, W, W, W, W, W, W] {
        INIT_REFS = "init_refs",
        PLAN = "plan",
        DECIDE_SMALL = "decide_small",
        DECIDE = "decide",
        DECIDE_8 = "decide" @ 8,
        DECIDE_32 = "decide" @ 32,
        BIG_BOUNDS = "big_bounds",
        BIG_OBJECT_BINS = "big_object_bins",
        BIG_OBJECT_SPLIT = "big_object_split",
        BIG_SPATIAL_BINS = "big_spatial_bins",
        BIG_SPATIAL_SPLIT = "big_spatial_split",
        CHOOSE = "choose",
        MARK = "mark",
        FINALIZE = "finalize",
        EMIT = "emit",
        SCATTER = "scatter",
        ARM = "arm",
        ADVANCE = "advance",
    }
}

impl Shader {
    /// The full source, includes resolved (each once).
    pub fn source(&self) -> String {
        source(self.name)
    }
}

/// Every WGSL file by name, includes unresolved.
pub const FILES: &[(&str, &str)] = &[
    ("common.wgsl", include_str!("../../shaders/common.wgsl")),
    ("layout.wgsl", include_str!("../../shaders/layout.wgsl")),
    ("centroid.wgsl", include_str!("../../shaders/centroid.wgsl")),
    ("morton_code.wgsl", include_str!("../../shaders/morton_code.wgsl")),
    ("bounds.wgsl", include_str!("../../shaders/bounds.wgsl")),
    ("morton.wgsl", include_str!("../../shaders/morton.wgsl")),
    ("scan.wgsl", include_str!("../../shaders/scan.wgsl")),
    ("sort.wgsl", include_str!("../../shaders/sort.wgsl")),
    ("blocks.wgsl", include_str!("../../shaders/blocks.wgsl")),
    ("top.wgsl", include_str!("../../shaders/top.wgsl")),
    ("sbvh.wgsl", include_str!("../../shaders/sbvh.wgsl")),
    ("trace_common.wgsl", include_str!("../../shaders/trace_common.wgsl")),
    ("trace_top.wgsl", include_str!("../../shaders/trace_top.wgsl")),
    ("trace_block.wgsl", include_str!("../../shaders/trace_block.wgsl")),
];

fn raw(name: &str) -> Option<&'static str> {
    FILES.iter().find(|(n, _)| *n == name).map(|(_, text)| *text)
}

/// The full source of the pass `name`, includes resolved (each once).
/// Every file it includes is registered (the naga test expands them all).
pub fn source(name: &str) -> String {
    let mut out = String::new();
    let mut seen = Vec::new();
    expand(&format!("{name}.wgsl"), &mut out, &mut seen);
    out
}

fn expand(file: &str, out: &mut String, seen: &mut Vec<String>) {
    if seen.iter().any(|s| s == file) {
        return;
    }
    seen.push(file.to_string());
    let text = raw(file).unwrap_or_else(|| panic!("shader file {file} is not registered"));
    for line in text.lines() {
        match line.trim().strip_prefix("#include") {
            Some(rest) => expand(rest.trim().trim_matches('"'), out, seen),
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
}
