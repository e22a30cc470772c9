//! Shared by the integration tests: the GPU context, or a reported skip.
#![allow(dead_code)]

use mlbvh::{Error, GpuContext, GpuOptions};

/// A GPU context with `options`, or `None` (test skipped, with a line on
/// stderr) when no adapter exists. Under `MLBVH_REQUIRE_GPU=1` a missing
/// adapter fails the test instead.
pub fn gpu_with(options: GpuOptions) -> Option<GpuContext> {
    match GpuContext::new(options) {
        Ok(ctx) => Some(ctx),
        Err(e @ (Error::NoAdapter(_) | Error::Device(_))) => {
            if mlbvh::build::require_gpu() {
                panic!("MLBVH_REQUIRE_GPU=1 but {e}");
            }
            // Straight to stderr, past the test harness's capture, so the
            // skip shows in the run's output.
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "SKIPPED {} (no GPU adapter): {e}", std::thread::current().name().unwrap_or("?"));
            None
        }
        Err(e) => panic!("{e}"),
    }
}

pub fn gpu() -> Option<GpuContext> {
    gpu_with(GpuOptions::default())
}

pub fn data(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(rel)
}
