//! Every GPU stage's output against its CPU twin, bit for bit, on lavapipe.

mod common;

use mlbvh::builder::blocks::{self, BoundarySource, CpuBoundaries, GpuBoundaries};
use mlbvh::builder::morton::Quantizer;
use mlbvh::builder::{GpuPlan, bounds, morton, sort};
use mlbvh::gpu::{GpuContext, scan, sort as radix};
use mlbvh::scene::synthetic::Soup;
use mlbvh::{GpuOptions, NoProgress, TriangleSource};

const SIZES: &[u64] = &[0, 1, 2, 3_001, 1 << 20];

fn rand_u64(n: usize, seed: u64, mask: u64) -> Vec<u64> {
    let mut rng = common::XorShift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    (0..n).map(|_| rng.next() & mask).collect()
}

#[test]
fn scan_matches_cpu() {
    let Some(ctx) = common::gpu() else { return };
    for &n in &[0usize, 1, 2, 1023, 1024, 1025, 5_000, 1_100_000] {
        let data: Vec<u32> = rand_u64(n, n as u64 + 3, 0xff).iter().map(|&v| v as u32).collect();
        let mut want = data.clone();
        scan::cpu(&mut want);
        if n == 0 {
            continue;
        }
        assert_eq!(scan::gpu(&ctx, &data).unwrap(), want, "n = {n}");
    }
}

#[test]
fn bounds_and_morton_match_cpu() {
    let Some(ctx) = common::gpu() else { return };
    stages_match_cpu(&ctx);
}

#[test]
fn stages_work_on_a_device_without_subgroups() {
    let Some(ctx) = common::gpu_with(GpuOptions { subgroups: false, ..Default::default() }) else { return };
    assert_eq!(ctx.subgroup_size(), None);
    stages_match_cpu(&ctx);
    let keys = rand_u64(100_000, 4, 0x7fff_ffff_ffff_ffff);
    let vals: Vec<u32> = (0..100_000).collect();
    let (mut k, mut v) = (keys.clone(), vals.clone());
    radix::cpu(&mut k, &mut v);
    assert!(radix::gpu(&ctx, &keys, &vals).unwrap() == (k, v));
}

/// The GPU bounds stage as the pipeline runs it.
fn gpu_bounds(ctx: &GpuContext, source: &dyn TriangleSource) -> mlbvh::bvh::Aabb {
    bounds::gpu(ctx, source, &GpuPlan::new(ctx), &NoProgress).unwrap()
}

fn stages_match_cpu(ctx: &GpuContext) {
    for &n in SIZES {
        let soup = Soup::new(n, 11);
        let b_cpu = bounds::cpu(&soup).unwrap();
        let b_gpu = gpu_bounds(ctx, &soup);
        assert_eq!(b_gpu.to_bits(), b_cpu.to_bits(), "bounds, n = {n}");
        let q = Quantizer::new(&b_cpu);
        let cpu = morton::cpu(&soup, &q).unwrap();
        let gpu = morton::gpu(ctx, &soup, &q).unwrap();
        assert_eq!(gpu.1, cpu.1, "ids, n = {n}");
        assert!(gpu.0 == cpu.0, "codes differ, n = {n}");
    }
}

/// Large triangles (key bit 63): the building's plaza and roof fans, and
/// boxes reaching beyond the centroid bounds by up to f32's range, which
/// the large test clamps. Morton keys and the whole blocking, large
/// triangles apart, match the CPU twin.
#[test]
fn large_triangles_match_cpu() {
    let Some(ctx) = common::gpu_with(GpuOptions { budget_bytes: 4 << 20, ..Default::default() }) else {
        return;
    };
    let building = mlbvh::scene::synthetic::Architecture::new(60_000, 2);
    let mut b = mlbvh::SceneBuilder::new();
    let soup = Soup::new(20_000, 7);
    for i in 0..20_000 {
        let t = soup.triangle(i);
        b.push_triangle(t).unwrap();
        // Every 97th triangle again with one vertex far out (even at
        // ±f32::MAX): large, its centroid clamped or not.
        if i % 97 == 0 {
            let far = [1e3f32, 1e30, -f32::MAX, f32::MAX][(i / 97) as usize % 4];
            let mut v = t.v;
            v[2][(i % 3) as usize] = far;
            b.push_triangle(mlbvh::Triangle { v }).unwrap();
        }
    }
    let mixed = b.finish().unwrap();
    let device = mlbvh::Device::Gpu(Box::new(ctx));
    let ctx = device.gpu().unwrap();
    for scene in [&building as &dyn TriangleSource, &mixed] {
        let b_cpu = bounds::cpu(scene).unwrap();
        let q = Quantizer::new(&b_cpu);
        let cpu = morton::cpu(scene, &q).unwrap();
        let large = cpu.0.iter().filter(|&&k| k & morton::LARGE_BIT != 0).count();
        assert!(large > 10 && large < scene.len() as usize / 10, "{large} large of {}", scene.len());
        assert!(morton::gpu(ctx, scene, &q).unwrap() == cpu, "keys differ");
        let options =
            mlbvh::builder::BlockOptions { cut: mlbvh::builder::cut::Cut::Morton, ..Default::default() };
        let gpu = mlbvh::builder::block_scene(&device, scene, &options).unwrap();
        let cpu = mlbvh::builder::block_scene(&mlbvh::Device::cpu(4 << 20), scene, &options).unwrap();
        assert!(gpu.keys == cpu.keys && gpu.ids == cpu.ids);
        assert_eq!(gpu.blocking, cpu.blocking);
        assert_eq!(cpu.blocking.large, large as u64);
        // SAH-cut blocks are the same on both backends too.
        let sah = mlbvh::builder::BlockOptions::default();
        let (g, c) = (
            mlbvh::builder::block_scene(&device, scene, &sah).unwrap(),
            mlbvh::builder::block_scene(&mlbvh::Device::cpu(4 << 20), scene, &sah).unwrap(),
        );
        assert!(g.ids == c.ids && g.blocking == c.blocking, "SAH-cut blocks differ between backends");
        // The large triangles are the last blocks, and only theirs.
        let first_large = cpu.ids.len() - large;
        assert!(
            cpu.blocks()
                .iter()
                .all(|b| b.start + b.len <= first_large as u64 || b.start >= first_large as u64)
        );
    }
}

#[test]
fn sort_matches_cpu() {
    let Some(ctx) = common::gpu() else { return };
    for &n in SIZES {
        // Few distinct high bits and many duplicates test stability.
        let keys = rand_u64(n as usize, n + 1, 0x7fff_0000_0000_00ff);
        let vals: Vec<u32> = (0..n as u32).collect();
        let (mut k, mut v) = (keys.clone(), vals.clone());
        radix::cpu(&mut k, &mut v);
        let (gk, gv) = radix::gpu(&ctx, &keys, &vals).unwrap();
        assert!(gk == k, "keys, n = {n}");
        assert!(gv == v, "values, n = {n}");
    }
}

#[test]
fn blocking_passes_match_cpu() {
    let Some(ctx) = common::gpu() else { return };
    for &n in SIZES {
        let mut keys = rand_u64(n as usize, n + 5, 0x7fff_ffff_ffff_ffff);
        keys.sort_unstable();
        let mut cpu = CpuBoundaries(&keys);
        let mut gpu = GpuBoundaries { ctx: &ctx, keys: &keys };
        assert_eq!(gpu.histogram().unwrap(), cpu.histogram().unwrap(), "histogram, n = {n}");
        for level in [0, 5, 20, 63] {
            assert!(
                gpu.boundaries(level).unwrap() == cpu.boundaries(level).unwrap(),
                "boundaries at {level}, n = {n}"
            );
        }
        let cap = (n / 7).max(1);
        assert_eq!(
            blocks::plan(n, &mut gpu, cap).unwrap(),
            blocks::plan(n, &mut cpu, cap).unwrap(),
            "plan, n = {n}"
        );
    }
}

/// Small bindings force every pass to chunk and the sort to segment.
#[test]
fn chunked_beyond_one_binding_matches_cpu() {
    let Some(ctx) = common::gpu_with(GpuOptions {
        budget_bytes: 8 << 20,
        max_binding_bytes: Some(256 << 10),
        ..Default::default()
    }) else {
        return;
    };
    let soup = Soup::new(200_000, 3);
    let b_cpu = bounds::cpu(&soup).unwrap();
    assert_eq!(gpu_bounds(&ctx, &soup).to_bits(), b_cpu.to_bits());
    let q = Quantizer::new(&b_cpu);
    assert!(morton::gpu(&ctx, &soup, &q).unwrap() == morton::cpu(&soup, &q).unwrap());
    let options = mlbvh::builder::BlockOptions::default();
    let gpu = mlbvh::builder::block_scene(&mlbvh::Device::Gpu(Box::new(ctx)), &soup, &options).unwrap();
    let cpu = mlbvh::builder::block_scene(&mlbvh::Device::cpu(8 << 20), &soup, &options).unwrap();
    assert!(gpu.segments > 1, "expected several sort segments, got {}", gpu.segments);
    assert!(gpu.keys == cpu.keys && gpu.ids == cpu.ids);
    assert_eq!(gpu.blocking, cpu.blocking);
    assert!(gpu.peak_gpu_bytes <= 8 << 20);
    assert_eq!(soup.len(), 200_000);
}

/// Real 128 MiB bindings: 4M triangles (144 MB) for bounds and Morton, and
/// 17M keys (136 MB) for the sort, in segments merged on the host.
#[test]
fn beyond_a_real_128_mib_binding_matches_cpu() {
    let Some(ctx) = common::gpu_with(GpuOptions {
        budget_bytes: 512 << 20,
        max_binding_bytes: None,
        ..Default::default()
    }) else {
        return;
    };
    assert!(ctx.max_binding_bytes() <= 1 << 30);
    let n = ctx.max_binding_bytes() / 36 + 100_000;
    let mut b = mlbvh::SceneBuilder::new();
    let soup = Soup::new(n, 17);
    for i in 0..n {
        b.push_triangle(soup.triangle(i)).unwrap();
    }
    let scene = b.finish().unwrap();
    let b_cpu = bounds::cpu(&scene).unwrap();
    assert_eq!(gpu_bounds(&ctx, &scene).to_bits(), b_cpu.to_bits());
    let q = Quantizer::new(&b_cpu);
    assert!(morton::gpu(&ctx, &scene, &q).unwrap() == morton::cpu(&scene, &q).unwrap());
    drop(scene);

    let n = (ctx.max_binding_bytes() / 8 + 1_000_000) as usize;
    let keys = rand_u64(n, 99, 0x7fff_ffff_ffff_ffff);
    let vals: Vec<u32> = (0..n as u32).collect();
    let (gk, gv) = sort::gpu_segmented(&ctx, &keys, &vals).unwrap();
    let (mut k, mut v) = (keys, vals);
    radix::cpu(&mut k, &mut v);
    assert!(gk == k && gv == v);
    assert!(ctx.budget().peak() <= 512 << 20);
}

/// A renderer's own device: mlbvh runs on it and leaves its error handler alone.
#[test]
fn runs_on_a_callers_device() {
    if common::gpu().is_none() {
        return;
    }
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(wgpu::util::initialize_adapter_from_env_or_default(&instance, None)).unwrap();
    let (device, queue) =
        pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap();
    let ctx = mlbvh::GpuContext::from_device(
        device,
        queue,
        GpuOptions { budget_bytes: 16 << 20, ..Default::default() },
    )
    .unwrap();
    let soup = Soup::new(50_000, 8);
    let options = mlbvh::builder::BlockOptions::default();
    let device = mlbvh::Device::Gpu(Box::new(ctx));
    let gpu = mlbvh::builder::block_scene(&device, &soup, &options).unwrap();
    let cpu = mlbvh::builder::block_scene(&mlbvh::Device::cpu(16 << 20), &soup, &options).unwrap();
    assert_eq!(gpu.digest(), cpu.digest());
    // The whole build too: a device of default limits (eight storage
    // buffers a stage, as WebGPU's) runs every pass.
    let out = std::env::temp_dir().join(format!("mlbvh-callers-device-{}.mlbvh", std::process::id()));
    let b = mlbvh::builder::file::BuildOptions::default();
    let r = mlbvh::builder::file::build_file(&device, &soup, &b, &out, &mlbvh::NoProgress).unwrap();
    let c =
        mlbvh::builder::file::build_file(&mlbvh::Device::cpu(16 << 20), &soup, &b, &out, &mlbvh::NoProgress)
            .unwrap();
    assert_eq!((r.blocks, r.references), (c.blocks, c.references));
    std::fs::remove_file(out).ok();
}

#[test]
fn over_budget_is_a_typed_error() {
    let Some(ctx) = common::gpu_with(GpuOptions { budget_bytes: 4 << 20, ..Default::default() }) else {
        return;
    };
    let keys = vec![1u64; 1 << 20];
    let vals = vec![0u32; 1 << 20];
    match radix::gpu(&ctx, &keys, &vals) {
        Err(mlbvh::Error::Budget { budget, .. }) => assert_eq!(budget, 4 << 20),
        other => panic!("expected a budget error, got {other:?}"),
    }
    assert_eq!(ctx.budget().in_use(), 0, "buffers of the failed call are returned");
    // The segmented sort fits the same keys into the same budget.
    assert!(sort::gpu_segmented(&ctx, &keys, &vals).is_ok());
    assert!(ctx.budget().peak() <= 4 << 20);
}

#[test]
fn top_level_lbvh_matches_cpu() {
    let Some(ctx) = common::gpu() else { return };
    use mlbvh::builder::top;
    use mlbvh::bvh::Aabb;
    let mut rng = common::XorShift(7);
    let mut r = || rng.f();
    let mut cases: Vec<Vec<Aabb>> = Vec::new();
    for n in [1usize, 2, 3, 100, 5000] {
        cases.push(
            (0..n)
                .map(|_| {
                    let p = glam::Vec3::new(r(), r(), r()) * 100.0;
                    Aabb { min: p, max: p + glam::Vec3::new(r(), r(), r()) * 5.0 + 0.01 }
                })
                .collect(),
        );
    }
    let same = Aabb { min: glam::Vec3::ZERO, max: glam::Vec3::ONE };
    cases.push(vec![same; 77]);
    for boxes in &cases {
        let cpu = top::build_cpu(boxes);
        let gpu = top::build_gpu(&ctx, boxes).unwrap();
        assert!(
            bytemuck::cast_slice::<_, u8>(&gpu) == bytemuck::cast_slice::<_, u8>(&cpu),
            "top-level tree differs for {} boxes",
            boxes.len()
        );
    }
}

/// `Backend::Auto` takes a hardware adapter, and the CPU backend (with a
/// notice naming the adapter) when the adapter is a software one; an
/// explicit `Backend::Gpu` takes either.
#[test]
fn auto_prefers_the_cpu_backend_over_a_software_adapter() {
    use mlbvh::{Backend, Device};
    let Some(ctx) = common::gpu() else { return };
    let (device, notice) = Device::open(Backend::Auto, GpuOptions::default()).unwrap();
    if ctx.is_software() {
        assert_eq!(device.name(), "cpu");
        let notice = notice.expect("a notice says why the CPU backend runs");
        assert!(notice.contains(ctx.adapter_name()) && notice.contains("software adapter"), "{notice}");
    } else {
        assert_eq!(device.name(), "gpu");
        assert_eq!(notice, None);
    }
    let (explicit, _) = Device::open(Backend::Gpu, GpuOptions::default()).unwrap();
    assert_eq!(explicit.name(), "gpu");
}
