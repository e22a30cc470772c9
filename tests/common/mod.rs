//! Shared by the integration tests: the GPU context, or a reported skip.
#![allow(dead_code)]

pub mod obvhs;

// Not every test that includes this module uses it.
#[allow(unused_imports)]
pub use obvhs::obvhs_hits;

use mlbvh::{Error, GpuContext, GpuOptions};

/// A GPU context with `options`, or `None` (test skipped, with a line on
/// stderr) when no adapter exists. Under `MLBVH_REQUIRE_GPU=1` a missing
/// adapter fails the test instead.
pub fn gpu_with(options: GpuOptions) -> Option<GpuContext> {
    match GpuContext::new(options) {
        Ok(ctx) => Some(ctx),
        Err(e @ (Error::NoAdapter(_) | Error::Device(_))) => {
            if mlbvh::require_gpu() {
                panic!("MLBVH_REQUIRE_GPU=1 but {e}");
            }
            // Straight to stderr, past the test harness's capture, so the
            // skip shows in the run's output.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {} (no GPU adapter): {e}",
                std::thread::current().name().unwrap_or("?")
            );
            None
        }
        Err(e) => panic!("{e}"),
    }
}

pub fn gpu() -> Option<GpuContext> {
    gpu_with(GpuOptions::default())
}

/// The tests' deterministic generator (xorshift64).
pub struct XorShift(pub u64);

impl XorShift {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    /// Uniform in [0, 1), 24 bits.
    pub fn f(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

pub fn data(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(rel)
}

/// Camera rays framing the box `[lo, hi]`, `w × h` pixels.
pub fn camera_rays(w: usize, h: usize, lo: glam::Vec3, hi: glam::Vec3) -> Vec<mlbvh::trace::Ray> {
    mlbvh::trace::pinhole_rays(w, h, mlbvh::trace::framing_eye(lo, hi), (lo + hi) * 0.5, 45.0)
}

/// Fraction of rays where two mlbvh tracers give the same triangle and t
/// within 1e-5 relative (the GPU against the CPU twin).
pub fn same_hits(a: &[mlbvh::trace::Hit], b: &[mlbvh::trace::Hit]) -> f64 {
    let same = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x.tri == y.tri && (!y.is_hit() || (x.t - y.t).abs() <= 1e-5 * y.t.abs()))
        .count();
    same as f64 / a.len().max(1) as f64
}

/// Builds `scene` on the CPU into a temporary `.mlbvh` with blocks for a
/// `gpu_budget` GPU, and opens it.
pub fn build_temp(scene: &mlbvh::Scene, name: &str, gpu_budget: u64) -> mlbvh::format::MlbvhFile {
    build_temp_with(scene, name, gpu_budget, &mlbvh::builder::file::BuildOptions::default())
}

/// [`build_temp`] with `options`.
pub fn build_temp_with(
    scene: &mlbvh::Scene,
    name: &str,
    gpu_budget: u64,
    options: &mlbvh::builder::file::BuildOptions,
) -> mlbvh::format::MlbvhFile {
    let out = std::env::temp_dir().join(format!("mlbvh-test-{}-{name}.mlbvh", std::process::id()));
    mlbvh::builder::file::build_file(
        &mlbvh::Device::cpu(gpu_budget),
        scene,
        options,
        &out,
        &mlbvh::NoProgress,
    )
    .unwrap();
    mlbvh::format::MlbvhFile::open(&out).unwrap()
}
