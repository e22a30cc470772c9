//! Build throughput (Mtris/s) and SAH of the MLBVH on the CPU backend and
//! the GPU backend (whatever adapter wgpu picks; lavapipe here) against
//! obvhs `medium_build()` and `slow_build()` over the whole scene, in the
//! same run (issue 10's bench):
//!
//! - `dragon-x5`: 5 copies of the bundled dragon scan (202,520 triangles)
//!   under random rigid transforms (`synthetic::Copies`), 1.0M triangles;
//! - `dragon-x35`: 35 copies, 7.1M triangles;
//! - `architecture-1M`: the procedural building (`synthetic::Architecture`).
//!
//! Each at a 64 MiB GPU budget, the building also at 4 MiB. An mlbvh build
//! is the whole process, `build_file` from the scene in memory to the
//! committed file; its phases (`BuildReport::seconds`) are printed under
//! it. The table comes from the faster of two timed runs of each builder
//! (one run where the first takes 5 s or more), with the SAH of
//! docs/FORMAT.md and ratios against obvhs medium (throughput: above 1 is
//! faster; SAH: below 1 is better). Then criterion rows (Melem/s = Mtris/s)
//! for the CPU backend and obvhs medium on `dragon-x5` only, as the table
//! is what matters.
//!
//! Environment: `MLBVH_BENCH_GPU=0` skips the GPU rows (a 7M-triangle GPU
//! build on lavapipe takes minutes); `MLBVH_BENCH_QUICK=1` skips the 7.1M
//! scene; `MLBVH_BENCH_CRITERION=0` skips the criterion rows.
//!
//! `cargo bench --bench build`

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
#[path = "../tests/common/mod.rs"]
mod common;

use mlbvh::builder::file::{BuildOptions, BuildReport, build_file};
use mlbvh::scene::synthetic::{Architecture, Copies};
use mlbvh::{Device, NoProgress};
use mlbvh::{GpuContext, GpuOptions, Scene, SceneBuilder, TriangleSource};
use std::time::{Duration, Instant};

/// Whether the environment variable `name` is set to something other
/// than `0` (unset: `default`).
fn flag(name: &str, default: bool) -> bool {
    std::env::var(name).map_or(default, |v| v != "0")
}

/// `source` as a scene in memory, so that a build reads no file.
fn in_memory(source: &dyn TriangleSource) -> Scene {
    let mut b = SceneBuilder::new();
    source
        .for_each_chunk(&mut |c| {
            for t in c.triangles {
                b.push_triangle(*t)?;
            }
            Ok(())
        })
        .unwrap();
    b.finish().unwrap()
}

/// One timed row: label, seconds, SAH, and an mlbvh build's report.
struct Row {
    label: String,
    secs: f64,
    sah: f64,
    report: Option<BuildReport>,
}

fn build(c: &mut Criterion) {
    let gpu_rows = flag("MLBVH_BENCH_GPU", true);
    let quick = flag("MLBVH_BENCH_QUICK", false);
    let dragon =
        Scene::load(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/good/dragon_vrip_res2.ply.gz")).unwrap();
    let mut scenes: Vec<(&str, Scene, Vec<u64>)> = vec![
        ("dragon-x5", in_memory(&Copies::new(&dragon, 5, 1).unwrap()), vec![64 << 20]),
        ("architecture-1M", in_memory(&Architecture::new(1_000_000, 1)), vec![64 << 20, 4 << 20]),
    ];
    if !quick {
        scenes.insert(1, ("dragon-x35", in_memory(&Copies::new(&dragon, 35, 1).unwrap()), vec![64 << 20]));
    }
    let out = std::env::temp_dir().join(format!("mlbvh-bench-{}.mlbvh", std::process::id()));
    let options = BuildOptions::default();
    for (name, scene, budgets) in &scenes {
        let n = scene.len_kept();
        let (tris, _) = common::obvhs::triangles(scene);
        // The faster of two runs when the first takes under 5 s: a first run
        // pays for the process's fresh pages (obvhs runs first and lost up
        // to 0.3 s of 0.85 s to them, which flattered mlbvh); slower rows
        // (the GPU's on lavapipe) run once.
        let timed = |label: String, f: &mut dyn FnMut() -> (f64, Option<BuildReport>)| {
            let t = Instant::now();
            let (sah, report) = f();
            let mut row = Row { label, secs: t.elapsed().as_secs_f64(), sah, report };
            if row.secs < 5.0 {
                let t = Instant::now();
                let (sah, report) = f();
                let secs = t.elapsed().as_secs_f64();
                if secs < row.secs {
                    row = Row { secs, sah, report, ..row };
                }
            }
            row
        };
        // obvhs does not depend on the budget: once a scene.
        let medium = timed("obvhs medium".into(), &mut || {
            (common::obvhs::sah(&common::obvhs::medium_bvh2(&tris)), None)
        });
        let slow = timed("obvhs slow".into(), &mut || {
            let b = obvhs::bvh2::builder::build_bvh2_from_tris(
                &tris,
                obvhs::BvhBuildParams::slow_build(),
                &mut Duration::default(),
            );
            (common::obvhs::sah(&b), None)
        });
        for &budget in budgets {
            let mut rows = Vec::new();
            let mib = budget >> 20;
            rows.push(timed(format!("mlbvh cpu {mib} MiB"), &mut || {
                let r = build_file(&Device::cpu(budget), scene, &options, &out, &NoProgress).unwrap();
                (r.sah, Some(r))
            }));
            if gpu_rows {
                match GpuContext::new(GpuOptions { budget_bytes: budget, ..Default::default() }) {
                    Ok(g) => {
                        let g = Device::Gpu(Box::new(g));
                        rows.push(timed(format!("mlbvh gpu {mib} MiB"), &mut || {
                            let r = build_file(&g, scene, &options, &out, &NoProgress).unwrap();
                            (r.sah, Some(r))
                        }));
                    }
                    Err(e) => eprintln!("GPU rows skipped: {e}"),
                }
            }
            eprintln!("{name}: {n} triangles, {mib} MiB budget");
            for r in rows.iter().chain([&medium, &slow]) {
                eprintln!(
                    "  {:17} {:8.3} s {:7.3} Mtris/s ({:.3}x obvhs medium)  SAH {:8.3} ({:.3}x obvhs medium)",
                    r.label,
                    r.secs,
                    n as f64 / r.secs / 1e6,
                    medium.secs / r.secs,
                    r.sah,
                    r.sah / medium.sah
                );
                if let Some(rep) = &r.report {
                    let s = rep.seconds;
                    eprintln!(
                        "  {:17} {} blocks; bounds {:.3} morton {:.3} sort {:.3} blocking {:.3} distribute {:.3} \
                         sbvh {:.3} write {:.3} (sbvh+write wall {:.3}) top {:.4} total {:.3}",
                        "",
                        rep.blocks,
                        s.bounds,
                        s.morton,
                        s.sort,
                        s.blocking,
                        s.distribute,
                        s.sbvh,
                        s.write,
                        s.build_write,
                        s.top,
                        s.total
                    );
                }
            }
        }
        if *name == "dragon-x5" && flag("MLBVH_BENCH_CRITERION", true) {
            let mut g = c.benchmark_group(format!("build/{name}"));
            g.throughput(Throughput::Elements(n))
                .sample_size(10)
                .warm_up_time(Duration::from_millis(100))
                .measurement_time(Duration::from_secs(5));
            g.bench_function("mlbvh-cpu-64MiB", |x| {
                x.iter(|| build_file(&Device::cpu(64 << 20), scene, &options, &out, &NoProgress).unwrap())
            });
            g.bench_function("obvhs-medium", |x| x.iter(|| common::obvhs::medium_bvh2(&tris)));
            g.finish();
        }
    }
    std::fs::remove_file(out).ok();
}

criterion_group!(benches, build);
criterion_main!(benches);
