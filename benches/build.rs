//! Build throughput (Mtris/s) and SAH of the MLBVH on the GPU backend
//! (whatever adapter wgpu picks; lavapipe here) and the CPU backend,
//! against obvhs `medium_build()` and `slow_build()` over the whole scene,
//! in the same run: the bundled dragon (202k triangles) and a generated
//! 1M-triangle scene, each cut into blocks at a 16 MiB budget.
//!
//! First a table from one timed run of each builder (with the SAH of
//! docs/FORMAT.md), then criterion rows (Melem/s = Mtris/s); the GPU's
//! criterion row runs on the dragon only, as a 1M-triangle GPU build on
//! lavapipe takes tens of seconds an iteration.
//!
//! `cargo bench --bench build`

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
#[path = "../tests/common/mod.rs"]
mod common;

use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::scene::synthetic::Soup;
use mlbvh::{Device, NoProgress};
use mlbvh::{GpuContext, GpuOptions, Scene, SceneBuilder, TriangleSource};
use std::time::{Duration, Instant};

fn build(c: &mut Criterion) {
    let dragon =
        Scene::load(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/good/dragon_vrip_res2.ply.gz")).unwrap();
    let soup = Soup::new(1_000_000, 11);
    let mut b = SceneBuilder::new();
    for i in 0..soup.len() {
        b.push_triangle(soup.triangle(i)).unwrap();
    }
    let soup = b.finish().unwrap();
    let out = std::env::temp_dir().join(format!("mlbvh-bench-{}.mlbvh", std::process::id()));
    let gpu = match GpuContext::new(GpuOptions { budget_bytes: 16 << 20, ..Default::default() }) {
        Ok(g) => Some(Device::Gpu(Box::new(g))),
        Err(e) => {
            eprintln!("GPU rows skipped: {e}");
            None
        }
    };
    for (name, scene) in [("dragon-202k", &dragon), ("soup-1M", &soup)] {
        let n = scene.len_kept();
        let options = BuildOptions::default();
        let (tris, _) = common::obvhs::triangles(scene);
        let mut rows = Vec::new();
        let mut timed = |label: &str, f: &mut dyn FnMut() -> f64| {
            let t = Instant::now();
            let sah = f();
            rows.push((label.to_string(), t.elapsed().as_secs_f64(), sah));
        };
        if let Some(g) = &gpu {
            timed("mlbvh gpu", &mut || build_file(g, scene, &options, &out, &NoProgress).unwrap().sah);
        }
        timed("mlbvh cpu", &mut || {
            build_file(&Device::cpu(16 << 20), scene, &options, &out, &NoProgress).unwrap().sah
        });
        timed("obvhs medium", &mut || common::obvhs::sah(&common::obvhs::medium_bvh2(&tris)));
        timed("obvhs slow", &mut || {
            common::obvhs::sah(&obvhs::bvh2::builder::build_bvh2_from_tris(
                &tris,
                obvhs::BvhBuildParams::slow_build(),
                &mut Duration::default(),
            ))
        });
        let medium = rows.iter().find(|r| r.0 == "obvhs medium").map_or(1.0, |r| r.2);
        for (label, secs, sah) in &rows {
            eprintln!(
                "{name:12} {label:13} {:8.3} s {:7.3} Mtris/s  SAH {sah:8.2}  ({:.3}x obvhs medium)",
                secs,
                n as f64 / secs / 1e6,
                sah / medium
            );
        }
        let mut g = c.benchmark_group(format!("build/{name}"));
        g.throughput(Throughput::Elements(n))
            .sample_size(10)
            .warm_up_time(Duration::from_millis(100))
            .measurement_time(Duration::from_secs(5));
        g.bench_function("mlbvh-cpu", |x| {
            x.iter(|| build_file(&Device::cpu(16 << 20), scene, &options, &out, &NoProgress).unwrap())
        });
        if let (Some(d), true) = (&gpu, n < 500_000) {
            g.bench_function("mlbvh-gpu", |x| {
                x.iter(|| build_file(d, scene, &options, &out, &NoProgress).unwrap())
            });
        }
        g.bench_function("obvhs-medium", |x| x.iter(|| common::obvhs::medium_bvh2(&tris)));
        g.bench_function("obvhs-slow", |x| {
            x.iter(|| {
                obvhs::bvh2::builder::build_bvh2_from_tris(
                    &tris,
                    obvhs::BvhBuildParams::slow_build(),
                    &mut Duration::default(),
                )
            })
        });
        g.finish();
    }
    std::fs::remove_file(out).ok();
}

criterion_group!(benches, build);
criterion_main!(benches);
