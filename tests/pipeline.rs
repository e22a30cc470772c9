//! The whole blocking pipeline: GPU and CPU agree on every bundled mesh,
//! on generated scenes beyond one binding, and on pathological inputs;
//! blocks partition the scene and fit the budget; the GPU stays within it.

mod common;

use glam::Vec3;
use mlbvh::Device;
use mlbvh::builder::{BlockOptions, Blocked, block_scene};
use mlbvh::scene::synthetic::Soup;
use mlbvh::{GpuOptions, Scene, SceneBuilder, TriangleSource};

fn gpu_device(budget: u64) -> Option<Device> {
    common::gpu_with(GpuOptions { budget_bytes: budget, max_binding_bytes: None, ..Default::default() })
        .map(|c| Device::Gpu(Box::new(c)))
}

/// Blocks are consecutive, cover every kept triangle exactly once and fit
/// `budget`.
fn check_blocks(r: &Blocked, source: &dyn TriangleSource, options: &BlockOptions, budget: u64) {
    let cap = options.working_set.capacity(budget);
    let mut next = 0;
    for b in r.blocks() {
        assert_eq!(b.start, next, "blocks are not consecutive");
        assert!(b.len >= 1 && b.len <= cap, "block of {} triangles over capacity {cap}", b.len);
        assert!(options.working_set.bytes(b.len, budget) <= budget);
        next += b.len;
    }
    assert_eq!(next, source.len());
    let mut ids = r.ids.clone();
    ids.sort_unstable();
    let mut want = Vec::new();
    source
        .for_each_chunk(&mut |c| {
            want.extend_from_slice(c.ids);
            Ok(())
        })
        .unwrap();
    assert!(ids == want, "sorted ids are not a permutation of the scene's ids");
    // Morton blocks are ranges of the sorted keys; SAH-cut blocks reorder
    // them (builder::cut).
    if options.cut == mlbvh::builder::cut::Cut::Morton {
        assert!(r.keys.windows(2).all(|w| w[0] <= w[1]), "keys not sorted");
    }
}

fn compare(name: &str, source: &dyn TriangleSource, budget: u64) {
    let options = BlockOptions::default();
    let cpu = block_scene(&Device::cpu(budget), source, &options).unwrap();
    check_blocks(&cpu, source, &options, budget);
    let Some(gpu) = gpu_device(budget) else { return };
    let g = block_scene(&gpu, source, &options).unwrap();
    assert_eq!(g.bounds.to_bits(), cpu.bounds.to_bits(), "{name}: bounds");
    assert!(g.keys == cpu.keys, "{name}: keys");
    assert!(g.ids == cpu.ids, "{name}: ids");
    assert_eq!(g.blocking, cpu.blocking, "{name}: blocking");
    assert_eq!(g.digest(), cpu.digest(), "{name}: digest");
    assert!(g.peak_gpu_bytes <= budget, "{name}: peak {} over budget {budget}", g.peak_gpu_bytes);
    assert!(g.peak_gpu_bytes > 0);
}

#[test]
fn bundled_meshes_gpu_equals_cpu_at_16_and_256_mib() {
    for file in [
        "good/bunny.obj",
        "good/dragon_vrip_res2.ply.gz",
        "good/dragon_vrip_res4.ply.gz",
        "good/clearcoat/ClearCoatTest.gltf",
    ] {
        let scene = Scene::load(common::data(file)).unwrap();
        for budget in [4 << 20, 16 << 20, 256 << 20] {
            compare(file, &scene, budget);
        }
    }
}

/// 5M triangles: 180 MB of vertices, beyond one 128 MiB binding; at 16 MiB
/// the sort runs in segments merged on the host.
#[test]
fn five_million_triangles_gpu_equals_cpu() {
    let soup = Soup::new(5_000_000, 42);
    for budget in [16 << 20, 256 << 20] {
        compare("soup 5M", &soup, budget);
    }
}

#[test]
fn runs_are_deterministic() {
    let soup = Soup::new(300_000, 9);
    let options = BlockOptions::default();
    let a = block_scene(&Device::cpu(8 << 20), &soup, &options).unwrap();
    let b = block_scene(&Device::cpu(8 << 20), &soup, &options).unwrap();
    assert_eq!(a.digest(), b.digest());
    let Some(gpu) = gpu_device(8 << 20) else { return };
    let c = block_scene(&gpu, &soup, &options).unwrap();
    let d = block_scene(&gpu, &soup, &options).unwrap();
    assert_eq!(c.digest(), d.digest());
    assert_eq!(a.digest(), c.digest());
}

fn scene_of(tris: impl IntoIterator<Item = [Vec3; 3]>) -> Scene {
    let mut b = SceneBuilder::new();
    for [a, c, d] in tris {
        b.push(a, c, d).unwrap();
    }
    b.finish_allow_empty()
}

#[test]
fn pathological_inputs_gpu_equals_cpu() {
    let n = 200_000;
    let t = |p: Vec3, s: f32| [p, p + Vec3::X * s, p + Vec3::Y * s];
    let cases: Vec<(&str, Scene)> = vec![
        ("empty", scene_of([])),
        ("one", scene_of([t(Vec3::ONE, 1.0)])),
        ("two", scene_of([t(Vec3::ZERO, 1.0), t(Vec3::ONE, 1.0)])),
        // Every centroid equal: no prefix can cut them; blocks split by count.
        ("all equal", scene_of((0..n).map(|_| t(Vec3::splat(3.0), 1.0)))),
        ("on a line", scene_of((0..n).map(|i| t(Vec3::new(i as f32 * 0.01, 5.0, 5.0), 0.001)))),
        (
            "huge",
            scene_of((0..n).map(|i| {
                let s = if i % 2 == 0 { 1.0 } else { -1.0 };
                t(Vec3::new(s * 3.0e38, (i as f32) * 1e33, -2.0e38), 1e37)
            })),
        ),
        (
            "tiny",
            scene_of((0..n).map(|i| t(Vec3::new(i as f32 * 1e-30, 1e-38, (i % 7) as f32 * 3e-39), 1e-31))),
        ),
        (
            "mixed scales",
            scene_of((0..n).map(|i| t(Vec3::splat(if i % 3 == 0 { 1e30 } else { i as f32 * 1e-3 }), 1e-2))),
        ),
    ];
    for (name, scene) in &cases {
        for budget in [4 << 20, 64 << 20] {
            compare(name, scene, budget);
        }
    }
    let options = BlockOptions::default();
    let eq = block_scene(&Device::cpu(4 << 20), &cases[3].1, &options).unwrap();
    assert!(eq.blocking.forced_splits >= 1, "equal centroids must be split by count");
    assert!(eq.blocks().len() as u64 >= n / options.working_set.capacity(4 << 20));
}

#[test]
fn non_finite_and_degenerate_triangles_are_dropped_and_counted() {
    let mut b = SceneBuilder::new();
    b.push(Vec3::ZERO, Vec3::X, Vec3::Y).unwrap();
    b.push(Vec3::new(f32::NAN, 0.0, 0.0), Vec3::X, Vec3::Y).unwrap();
    b.push(Vec3::ZERO, Vec3::new(f32::INFINITY, 0.0, 0.0), Vec3::Y).unwrap();
    b.push(Vec3::ZERO, Vec3::X, Vec3::X * 3.0).unwrap();
    b.push(Vec3::ONE, Vec3::ONE, Vec3::ONE).unwrap();
    b.push(Vec3::Z, Vec3::X, Vec3::Y).unwrap();
    let s = b.finish().unwrap();
    assert_eq!(s.dropped().non_finite, 2);
    assert_eq!(s.dropped().degenerate, 2);
    assert_eq!(s.len_kept(), 2);
    compare("dropped", &s, 16 << 20);
    let r = block_scene(&Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), &s, &BlockOptions::default()).unwrap();
    let mut ids = r.ids.clone();
    ids.sort_unstable();
    assert_eq!(ids, vec![0, 5], "ids stay those of input order");
}

#[test]
fn budget_below_minimum_is_an_error() {
    let soup = Soup::new(10, 1);
    let e = block_scene(&Device::cpu(1 << 20), &soup, &BlockOptions::default()).unwrap_err();
    assert!(e.to_string().contains("gpu budget"), "{e}");
}
