//! A RAM budget for the build (`BuildOptions::ram_budget`): past half of
//! it the blocks' triangles go to a scratch file beside the output and
//! come back a block at a time, and the blocking itself streams
//! through sorted runs on disk (`builder::external`). The file is the
//! in-memory build's, byte for byte, on both backends and for a scene cut
//! in units of several triangles; no scratch is left behind, whether the
//! build succeeds or fails at any pass, and a crashed build's scratch is
//! removed by the next build of the same output.

mod common;

use mlbvh::builder::file::{BuildOptions, BuildReport, build_file};
use mlbvh::scene::Chunk;
use mlbvh::{Device, Error, NoProgress, Scene, TriangleSource};
use std::cell::Cell;
use std::path::{Path, PathBuf};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mlbvh-spill-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Names in `d` other than `keep`.
fn others(d: &Path, keep: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !keep.contains(&n.as_str()))
        .collect();
    v.sort();
    v
}

fn build(
    device: &Device,
    scene: &dyn TriangleSource,
    ram: Option<u64>,
    out: &Path,
) -> mlbvh::Result<BuildReport> {
    let options = BuildOptions { ram_budget: ram, ..Default::default() };
    build_file(device, scene, &options, out, &NoProgress)
}

#[test]
fn spilled_blocks_build_the_in_memory_file_on_both_backends() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let d = dir("same");
    let (a, b) = (d.join("memory.mlbvh"), d.join("spilled.mlbvh"));
    let mut devices = vec![Device::cpu(4 << 20)];
    if let Some(g) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 16 << 20, ..Default::default() }) {
        devices.push(Device::Gpu(Box::new(g)));
    }
    for device in &devices {
        let m = build(device, &scene, None, &a).unwrap();
        assert_eq!(m.spilled_bytes, 0);
        // 202,520 triangles take 8.1 MB: a 1 MiB budget spills them, 64 MiB not.
        assert_eq!(build(device, &scene, Some(64 << 20), &b).unwrap().spilled_bytes, 0);
        let s = build(device, &scene, Some(1 << 20), &b).unwrap();
        assert_eq!(s.spilled_bytes, 40 * 202_520);
        assert!(s.blocks > 5, "{} blocks", s.blocks);
        assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "{}: files differ", device.name());
        assert_eq!(others(&d, &["memory.mlbvh", "spilled.mlbvh"]), Vec::<String>::new());
    }
    std::fs::remove_dir_all(d).ok();
}

/// 100 copies of the small dragon side by side: 1.27M triangles, over
/// one chunk and over [`mlbvh::builder::cut::MAX_UNITS`], so the cut
/// works on units of several triangles.
fn hundred_dragons() -> Scene {
    let tris = Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap();
    let mut b = mlbvh::SceneBuilder::new();
    for k in 0..100 {
        tris.for_each_chunk(&mut |c| {
            for t in c.triangles {
                let o = glam::Vec3::new(k as f32 * 0.3, 0.0, 0.0);
                b.push(t.vertex(0) + o, t.vertex(1) + o, t.vertex(2) + o)?;
            }
            Ok(())
        })
        .unwrap();
    }
    let scene = b.finish().unwrap();
    assert!(scene.len() > 1 << 20);
    assert!(scene.len() > mlbvh::builder::cut::MAX_UNITS);
    scene
}

/// The streamed blocking: sorted runs (CPU, or keyed and sorted on the
/// GPU) spilled and merged three times, the cut on units of several
/// triangles gathered from the first two merges, and each block's
/// triangles from the third. The same file as the CPU's in memory, on both backends.
#[test]
fn streamed_blocking_builds_the_in_memory_file() {
    let scene = hundred_dragons();
    let d = dir("streamed");
    let (a, b) = (d.join("memory.mlbvh"), d.join("streamed.mlbvh"));
    let cpu = Device::cpu(16 << 20);
    let m = build(&cpu, &scene, None, &a).unwrap();
    assert_eq!((m.sort_runs, m.run_bytes, m.spilled_bytes), (1, 0, 0));
    let a_bytes = std::fs::read(&a).unwrap();
    let mut devices = vec![cpu];
    if let Some(g) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 16 << 20, ..Default::default() }) {
        devices.push(Device::Gpu(Box::new(g)));
    }
    for device in &devices {
        let s = build(device, &scene, Some(8 << 20), &b).unwrap();
        // 4 MiB runs: of 48-byte records on the CPU; on the GPU, of 112
        // host bytes a triangle while it sorts them.
        let per = if device.gpu().is_some() { 112 } else { 48 };
        let runs = scene.len().div_ceil((4 << 20) / per);
        assert_eq!(s.sort_runs as u64, runs, "{}", device.name());
        assert_eq!(s.run_bytes, 48 * scene.len());
        assert_eq!(s.spilled_bytes, 40 * scene.len());
        assert_eq!((s.blocks, s.references), (m.blocks, m.references));
        assert!(a_bytes == std::fs::read(&b).unwrap(), "{}: files differ", device.name());
        assert_eq!(others(&d, &["memory.mlbvh", "streamed.mlbvh"]), Vec::<String>::new());
    }
    std::fs::remove_dir_all(d).ok();
}

/// A scene that fails on pass `fail` (1 = the first `for_each_chunk`).
struct Failing<'a> {
    scene: &'a Scene,
    fail: u32,
    passes: Cell<u32>,
}

impl TriangleSource for Failing<'_> {
    fn len(&self) -> u64 {
        self.scene.len()
    }
    fn input_triangles(&self) -> u64 {
        self.scene.input_triangles()
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> mlbvh::Result<()>) -> mlbvh::Result<()> {
        self.passes.set(self.passes.get() + 1);
        let pass = self.passes.get();
        let mut seen = 0usize;
        self.scene.for_each_chunk(&mut |c| {
            // Fails half way through the pass, chunk by chunk.
            seen += c.triangles.len();
            if pass == self.fail && seen > self.scene.len() as usize / 2 {
                return Err(Error::InvalidOption { name: "test", what: format!("pass {pass} fails") });
            }
            f(c)
        })
    }
}

#[test]
fn no_scratch_is_left_whatever_pass_fails_and_a_crashed_ones_goes() {
    let scene = hundred_dragons();
    let d = dir("fail");
    let out = d.join("out.mlbvh");
    let mut passes = 0;
    for fail in 1.. {
        let s = Failing { scene: &scene, fail, passes: Cell::new(0) };
        match build(&Device::cpu(16 << 20), &s, Some(1 << 20), &out) {
            Err(e) => assert!(e.to_string().contains(&format!("pass {fail} fails")), "{e}"),
            Ok(r) => {
                assert!(r.spilled_bytes > 0);
                passes = s.passes.get();
                break;
            }
        }
        assert_eq!(others(&d, &[]), Vec::<String>::new(), "after a failure in pass {fail}");
    }
    // Bounds and the sorted runs; the rest reads the runs.
    assert_eq!(passes, 2);
    assert_eq!(others(&d, &["out.mlbvh"]), Vec::<String>::new());
    // A killed build's scratch (unlocked, of this output's temporaries'
    // name) goes with the next build of the output.
    let stale = d.join(".out.mlbvh.mlbvh-tmp-4242424-0");
    std::fs::write(&stale, vec![0u8; 4096]).unwrap();
    build(&Device::cpu(16 << 20), &scene, Some(1 << 20), &out).unwrap();
    assert!(!stale.exists());
    assert_eq!(others(&d, &["out.mlbvh"]), Vec::<String>::new());
    std::fs::remove_dir_all(d).ok();
}

/// The scratch file in a folder of its own (`BuildOptions::scratch`): the
/// same file, nothing left in either folder, a crashed build's scratch
/// there removed by the next build of the output; a folder that does not
/// exist is an error naming it, and no output is made.
#[test]
fn the_scratch_goes_in_the_folder_given() {
    let scene = Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap();
    let (d, s) = (dir("out"), dir("scratch"));
    let (a, b) = (d.join("memory.mlbvh"), d.join("spilled.mlbvh"));
    build(&Device::cpu(4 << 20), &scene, None, &a).unwrap();
    let stale = s.join(".spilled.mlbvh.mlbvh-tmp-4242424-0");
    std::fs::write(&stale, b"").unwrap();
    let options = BuildOptions { ram_budget: Some(1 << 16), scratch: Some(s.clone()), ..Default::default() };
    let r = build_file(&Device::cpu(4 << 20), &scene, &options, &b, &NoProgress).unwrap();
    assert!(r.spilled_bytes > 0);
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "files differ");
    assert!(!stale.exists(), "the stale scratch stays");
    assert_eq!(others(&s, &[]), Vec::<String>::new());
    assert_eq!(others(&d, &["memory.mlbvh", "spilled.mlbvh"]), Vec::<String>::new());
    let missing = s.join("not-there");
    let c = d.join("c.mlbvh");
    let options =
        BuildOptions { ram_budget: Some(1 << 16), scratch: Some(missing.clone()), ..Default::default() };
    let e = build_file(&Device::cpu(4 << 20), &scene, &options, &c, &NoProgress).unwrap_err().to_string();
    assert!(e.contains("not-there"), "{e}");
    assert!(!c.exists());
    assert_eq!(others(&d, &["memory.mlbvh", "spilled.mlbvh"]), Vec::<String>::new());
    std::fs::remove_dir_all(d).ok();
    std::fs::remove_dir_all(s).ok();
}
