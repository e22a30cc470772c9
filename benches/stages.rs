//! Throughput (Mtris/s, shown by criterion as Melem/s) of the blocking
//! stages — bounds, Morton codes, sort, blocking, and all of them
//! together — on the GPU backend (whatever adapter wgpu picks; lavapipe
//! here) and on the CPU backend, on the bundled Stanford dragon (202k
//! triangles) and a generated 2M-triangle scene.
//!
//! `cargo bench --bench stages`; GPU rows are left out when no adapter exists.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use mlbvh::Device;
use mlbvh::builder::blocks;
use mlbvh::builder::morton::Quantizer;
use mlbvh::builder::{BlockOptions, GpuPlan, block_scene, bounds, morton, sort};
use mlbvh::gpu::sort as radix;
use mlbvh::scene::synthetic::Soup;
use mlbvh::{GpuContext, GpuOptions, NoProgress, Scene, TriangleSource};
use std::time::Duration;

const BUDGET: u64 = 64 << 20;

fn scenes() -> Vec<(&'static str, Box<dyn TriangleSource>)> {
    let dragon = Scene::load(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/good/dragon_vrip_res2.ply.gz"))
        .expect("bundled dragon");
    // The generated scene is materialised once, so its generator's cost
    // stays out of the stage timings.
    let soup = Soup::new(2_000_000, 5);
    let mut b = mlbvh::SceneBuilder::new();
    for i in 0..soup.len() {
        b.push_triangle(soup.triangle(i)).unwrap();
    }
    vec![("dragon-202k", Box::new(dragon)), ("soup-2M", Box::new(b.finish().unwrap()))]
}

fn stages(c: &mut Criterion) {
    let device = match GpuContext::new(GpuOptions {
        budget_bytes: BUDGET,
        max_binding_bytes: None,
        ..Default::default()
    }) {
        Ok(g) => Some(Device::Gpu(Box::new(g))),
        Err(e) => {
            eprintln!("GPU rows skipped: {e}");
            None
        }
    };
    let gpu = device.as_ref().and_then(Device::gpu);
    let cap = blocks::WorkingSet::default().capacity(BUDGET);
    for (name, scene) in scenes() {
        let src: &dyn TriangleSource = scene.as_ref();
        let n = src.len();
        let b = bounds::cpu(src).unwrap();
        let q = Quantizer::new(&b);
        let (keys, ids) = morton::cpu(src, &q).unwrap();
        let (mut sk, mut si) = (keys.clone(), ids.clone());
        sort::cpu(&mut sk, &mut si);

        let mut g = c.benchmark_group(format!("stages/{name}"));
        g.throughput(Throughput::Elements(n))
            .sample_size(10)
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(3));
        g.bench_function(BenchmarkId::new("bounds", "cpu"), |x| x.iter(|| bounds::cpu(src).unwrap()));
        g.bench_function(BenchmarkId::new("morton", "cpu"), |x| x.iter(|| morton::cpu(src, &q).unwrap()));
        g.bench_function(BenchmarkId::new("sort", "cpu"), |x| {
            x.iter(|| {
                let (mut k, mut v) = (keys.clone(), ids.clone());
                sort::cpu(&mut k, &mut v);
                k
            })
        });
        g.bench_function(BenchmarkId::new("blocking", "cpu"), |x| x.iter(|| blocks::cpu(&sk, cap).unwrap()));
        if let Some(ctx) = gpu {
            g.bench_function(BenchmarkId::new("bounds", "gpu"), |x| {
                x.iter(|| bounds::gpu(ctx, src, &GpuPlan::new(ctx), &NoProgress).unwrap())
            });
            g.bench_function(BenchmarkId::new("morton", "gpu"), |x| {
                x.iter(|| morton::gpu(ctx, src, &q).unwrap())
            });
            if n * 12 * 3 < BUDGET {
                g.bench_function(BenchmarkId::new("sort", "gpu"), |x| {
                    x.iter(|| radix::gpu(ctx, &keys, &ids).unwrap())
                });
            }
            g.bench_function(BenchmarkId::new("blocking", "gpu"), |x| {
                x.iter(|| blocks::gpu(ctx, &sk, cap).unwrap())
            });
        }
        g.finish();

        let mut g = c.benchmark_group(format!("pipeline/{name}"));
        g.throughput(Throughput::Elements(n))
            .sample_size(10)
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(5));
        let options = BlockOptions::default();
        let cpu = Device::cpu(BUDGET);
        g.bench_function("cpu", |x| x.iter(|| block_scene(&cpu, src, &options).unwrap()));
        if let Some(dev) = &device {
            g.bench_function("gpu", |x| x.iter(|| block_scene(dev, src, &options).unwrap()));
        }
        g.finish();
    }
}

criterion_group!(benches, stages);
criterion_main!(benches);
