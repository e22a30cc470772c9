//! Build throughput (Mtris/s, criterion's Melem/s) and SAH of the MLBVH
//! (CPU backend; the per-block SBVH has no GPU pass yet) against obvhs
//! `medium_build()` and `slow_build()` over the whole scene, in the same
//! run: the bundled dragon (202k triangles) and a generated 1M-triangle
//! scene, each cut into blocks at a 16 MiB budget. SAH is printed once per
//! row with the definition in docs/FORMAT.md.
//!
//! `cargo bench --bench build`

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use glam::Vec3A;
use mlbvh::build::file::{BuildOptions, build_file};
use mlbvh::build::{BlockOptions, Device, NoProgress};
use mlbvh::scene::synthetic::Soup;
use mlbvh::{Scene, SceneBuilder, TriangleSource};
use std::time::Duration;

fn obvhs_tris(s: &dyn TriangleSource) -> Vec<obvhs::triangle::Triangle> {
    let mut v = Vec::new();
    s.for_each_chunk(&mut |c| {
        v.extend(c.triangles.iter().map(|t| obvhs::triangle::Triangle {
            v0: Vec3A::from_array(t.v[0]),
            v1: Vec3A::from_array(t.v[1]),
            v2: Vec3A::from_array(t.v[2]),
        }));
        Ok(())
    })
    .unwrap();
    v
}

fn obvhs_sah(b: &obvhs::bvh2::Bvh2) -> f64 {
    let nodes: Vec<mlbvh::bvh::Node> = b
        .nodes
        .iter()
        .map(|n| mlbvh::bvh::Node { min: n.aabb.min.to_array(), first: 0, max: n.aabb.max.to_array(), count: n.prim_count })
        .collect();
    mlbvh::bvh::sah(&nodes)
}

fn build(c: &mut Criterion) {
    let dragon = Scene::load(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/good/dragon_vrip_res2.ply.gz")).unwrap();
    let soup = Soup::new(1_000_000, 11);
    let mut b = SceneBuilder::new();
    for i in 0..soup.len() {
        b.push_triangle(soup.triangle(i)).unwrap();
    }
    let soup = b.finish().unwrap();
    let out = std::env::temp_dir().join(format!("mlbvh-bench-{}.mlbvh", std::process::id()));
    for (name, scene) in [("dragon-202k", &dragon), ("soup-1M", &soup)] {
        let n = scene.len_kept();
        let options = BuildOptions { blocks: BlockOptions { gpu_budget: 16 << 20, ..Default::default() }, ..Default::default() };
        let report = build_file(&Device::Cpu, scene, &options, &out, &NoProgress).unwrap();
        let tris = obvhs_tris(scene);
        let mut d = Duration::ZERO;
        let medium = obvhs_sah(&obvhs::bvh2::builder::build_bvh2_from_tris(&tris, obvhs::BvhBuildParams::medium_build(), &mut d));
        let slow = obvhs_sah(&obvhs::bvh2::builder::build_bvh2_from_tris(&tris, obvhs::BvhBuildParams::slow_build(), &mut d));
        eprintln!(
            "{name}: mlbvh cpu SAH {:.2} ({} blocks, {:.3}x references) | obvhs medium SAH {medium:.2} (ratio {:.3}) | obvhs slow SAH {slow:.2} (ratio {:.3})",
            report.sah,
            report.blocks,
            report.references as f64 / n as f64,
            report.sah / medium,
            report.sah / slow
        );
        let mut g = c.benchmark_group(format!("build/{name}"));
        g.throughput(Throughput::Elements(n)).sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_secs(5));
        g.bench_function("mlbvh-cpu", |x| x.iter(|| build_file(&Device::Cpu, scene, &options, &out, &NoProgress).unwrap()));
        g.bench_function("obvhs-medium", |x| {
            x.iter(|| obvhs::bvh2::builder::build_bvh2_from_tris(&tris, obvhs::BvhBuildParams::medium_build(), &mut Duration::default()))
        });
        g.bench_function("obvhs-slow", |x| {
            x.iter(|| obvhs::bvh2::builder::build_bvh2_from_tris(&tris, obvhs::BvhBuildParams::slow_build(), &mut Duration::default()))
        });
        g.finish();
    }
    std::fs::remove_file(out).ok();
}

criterion_group!(benches, build);
criterion_main!(benches);
