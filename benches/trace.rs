//! Tracing throughput (Mrays/s) through a `.mlbvh`: mlbvh GPU (whatever
//! adapter wgpu picks; lavapipe here) with everything resident, mlbvh GPU
//! with a budget of 1/8 of the file (at least mlbvh's 4 MiB minimum), mlbvh
//! CPU, and obvhs CWBVH closest-hit traversal on all cores, in one run: the
//! bundled dragon and a generated 1M-triangle scene, 1M random rays (the
//! paper's: origin in the scene box, direction on the sphere) and 1M camera
//! rays (1000 x 1000). Each mlbvh tracer is made once and kept, as a
//! renderer would (the resident one uploads its blocks on its first run).
//! First a table from one timed run of each (with the agreement against
//! obvhs), then criterion rows on every tenth ray (100k).
//!
//! `cargo bench --bench trace`

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use glam::Vec3;
use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::format::MlbvhFile;
use mlbvh::trace::{Hit, Query, Ray, TraceOptions, Tracer, agreement, random_rays};
use mlbvh::{Device, NoProgress};
use mlbvh::{GpuContext, GpuOptions, Scene, SceneBuilder, TriangleSource};
use std::cell::RefCell;
use std::time::{Duration, Instant};

use common::camera_rays;

/// obvhs's CWBVH over `scene`, built with `medium_build()`: the yardstick.
fn obvhs_cwbvh(scene: &Scene) -> common::obvhs::Reference<obvhs::cwbvh::CwBvh> {
    let (tris, ids) = common::obvhs::triangles(scene);
    let bvh = obvhs::cwbvh::builder::build_cwbvh_from_tris(
        &tris,
        obvhs::BvhBuildParams::medium_build(),
        &mut Duration::default(),
    );
    common::obvhs::Reference { bvh, tris, ids }
}

fn bench(c: &mut Criterion) {
    let dragon =
        Scene::load(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/good/dragon_vrip_res2.ply.gz")).unwrap();
    let soup_src = mlbvh::scene::synthetic::Soup::new(1_000_000, 11);
    let mut b = SceneBuilder::new();
    for i in 0..soup_src.len() {
        b.push_triangle(soup_src.triangle(i)).unwrap();
    }
    let soup = b.finish().unwrap();
    for (name, scene) in [("dragon-202k", &dragon), ("soup-1M", &soup)] {
        let path =
            std::env::temp_dir().join(format!("mlbvh-bench-trace-{}-{name}.mlbvh", std::process::id()));
        let options = BuildOptions::default();
        build_file(&Device::cpu(16 << 20), scene, &options, &path, &NoProgress).unwrap();
        let f = MlbvhFile::open(&path).unwrap();
        let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
        let theirs = obvhs_cwbvh(scene);
        let small = (f.header().file_len / 8).max(4 << 20);
        let gpu = |budget| {
            GpuContext::new(GpuOptions { budget_bytes: budget, ..Default::default() })
                .ok()
                .map(|c| Device::Gpu(Box::new(c)))
        };
        let (resident, paged, cpu) = (gpu(512 << 20), gpu(small), Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES));
        // One tracer each, kept across runs as a renderer would: the
        // resident GPU tracer uploads its blocks on the first run only.
        let mut tracers: Vec<(&str, RefCell<Tracer>)> =
            vec![("mlbvh cpu", RefCell::new(Tracer::new(&f, &cpu, TraceOptions::default()).unwrap()))];
        if let Some(d) = &resident {
            tracers.push((
                "mlbvh gpu resident",
                RefCell::new(Tracer::new(&f, d, TraceOptions::default()).unwrap()),
            ));
        }
        if let Some(d) = &paged {
            let opts = TraceOptions { ram_budget: f.header().file_len / 4, ..Default::default() };
            tracers.push(("mlbvh gpu eighth", RefCell::new(Tracer::new(&f, d, opts).unwrap())));
        }
        for (kind, rays) in
            [("random", random_rays(1_000_000, lo, hi, 3)), ("camera", camera_rays(1000, 1000, lo, hi))]
        {
            let t = Instant::now();
            let reference = theirs.closest_all(&rays);
            let obvhs_secs = t.elapsed().as_secs_f64();
            eprintln!(
                "{name:12} {kind:7} obvhs cwbvh closest         {:7.3} Mrays/s",
                rays.len() as f64 / obvhs_secs / 1e6
            );
            for query in [Query::Closest, Query::Any] {
                for (label, tracer) in &tracers {
                    let t = Instant::now();
                    let (hits, s): (Vec<Hit>, _) = tracer.borrow_mut().trace(&rays, query).unwrap();
                    let secs = t.elapsed().as_secs_f64();
                    let agree = if query == Query::Closest {
                        format!("agreement {:.6}", agreement(&hits, &reference))
                    } else {
                        String::new()
                    };
                    eprintln!(
                        "{name:12} {kind:7} {label:18} {query:?} {:7.3} Mrays/s  records {} skipped {} ({:.1}%)  batches {}  uploads {}  read {:.1} MiB of {:.1} MiB  top {:.2} s cluster {:.2} s blocks {:.2} s io {:.2} s  {agree}",
                        rays.len() as f64 / secs / 1e6,
                        s.records,
                        s.records_skipped,
                        100.0 * s.records_skipped as f64 / s.records.max(1) as f64,
                        s.batches,
                        s.block_uploads,
                        s.bytes_read as f64 / (1 << 20) as f64,
                        f.header().file_len as f64 / (1 << 20) as f64,
                        s.seconds_top,
                        s.seconds_cluster,
                        s.seconds_blocks,
                        s.seconds_io_wait
                    );
                }
            }
            // Every tenth ray: a camera's first rows alone would be mostly misses.
            let sub: Vec<Ray> = rays.iter().step_by(10).copied().collect();
            let sub = &sub[..];
            let mut g = c.benchmark_group(format!("trace/{name}/{kind}"));
            g.throughput(Throughput::Elements(sub.len() as u64))
                .sample_size(10)
                .warm_up_time(Duration::from_millis(100))
                .measurement_time(Duration::from_secs(3));
            for (label, tracer) in &tracers {
                g.bench_function(label.replace(' ', "-"), |x| {
                    x.iter(|| tracer.borrow_mut().trace(sub, Query::Closest).unwrap())
                });
            }
            g.bench_function("obvhs-cwbvh", |x| x.iter(|| theirs.closest_all(sub)));
            g.finish();
        }
        drop(tracers);
        std::fs::remove_file(path).ok();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
