//! The WGSL sources, their bindings and entry points, declared once.
//!
//! Each pass lives in `shaders/<name>.wgsl`; shared code in
//! `common.wgsl` / `centroid.wgsl` / `morton_code.wgsl` is pulled in by `#include "file"`
//! lines, resolved here (a tiny preprocessor, as vello does).

use super::kernel::Binding::{self, ReadOnly as R, ReadWrite as W, Uniform as U};

/// Bindings (slot = position) and entry points of one shader file.
#[derive(Clone, Copy, Debug)]
pub struct Spec {
    pub name: &'static str,
    pub bindings: &'static [Binding],
    pub entries: &'static [&'static str],
}

/// Every pass shader, for the kernel cache and the naga validation test.
pub const ALL: &[Spec] = &[
    Spec { name: "bounds", bindings: &[U, R, W, W], entries: &["partial", "finish"] },
    Spec { name: "morton", bindings: &[U, R, R, W, W], entries: &["main"] },
    Spec { name: "scan", bindings: &[U, W, W], entries: &["reduce", "scan_blocks"] },
    Spec { name: "sort", bindings: &[U, R, R, W, W, W], entries: &["histogram", "scatter"] },
    Spec { name: "blocks", bindings: &[U, R, W, W, W, W], entries: &["split_levels", "flag", "compact"] },
    Spec { name: "top", bindings: &[U, R, W, W, W, W, W], entries: &["codes", "radix", "refit", "finish"] },
    Spec { name: "trace_top", bindings: &[U, R, R, W, W, W, W], entries: &["count", "write"] },
    Spec {
        name: "trace_block",
        bindings: &[U, R, R, R, R, R, W, W],
        entries: &["clear", "tally", "intersect"],
    },
    Spec {
        name: "sbvh",
        bindings: &[U, R, W, W, W, W, W, W, W],
        entries: &[
            "init_refs",
            "decide",
            "decide@8",
            "decide@32",
            "choose",
            "mark",
            "finalize",
            "emit",
            "scatter",
        ],
    },
];

fn raw(name: &str) -> Option<&'static str> {
    Some(match name {
        "common.wgsl" => include_str!("../../shaders/common.wgsl"),
        "centroid.wgsl" => include_str!("../../shaders/centroid.wgsl"),
        "morton_code.wgsl" => include_str!("../../shaders/morton_code.wgsl"),
        "bounds.wgsl" => include_str!("../../shaders/bounds.wgsl"),
        "morton.wgsl" => include_str!("../../shaders/morton.wgsl"),
        "scan.wgsl" => include_str!("../../shaders/scan.wgsl"),
        "sort.wgsl" => include_str!("../../shaders/sort.wgsl"),
        "blocks.wgsl" => include_str!("../../shaders/blocks.wgsl"),
        "top.wgsl" => include_str!("../../shaders/top.wgsl"),
        "sbvh.wgsl" => include_str!("../../shaders/sbvh.wgsl"),
        "trace_common.wgsl" => include_str!("../../shaders/trace_common.wgsl"),
        "trace_top.wgsl" => include_str!("../../shaders/trace_top.wgsl"),
        "trace_block.wgsl" => include_str!("../../shaders/trace_block.wgsl"),
        _ => return None,
    })
}

/// The spec of the pass `name`.
pub fn spec(name: &str) -> Spec {
    *ALL.iter().find(|s| s.name == name).unwrap_or_else(|| panic!("no shader spec named {name}"))
}

/// The full source of the pass `name`, includes resolved (each once).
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
