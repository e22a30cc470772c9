//! The tracer's acceptance sweep: every bundled good mesh and a
//! 1.2M-triangle scene (six dragons), 1M random rays (the paper's) and 1M
//! camera rays each. On each: the CPU and GPU tracers agree with obvhs's
//! closest hits on at least 99.99% of rays and with each other; then again
//! with the GPU holding only 1/8 of the file's blocks (a budget of 1/8 of
//! the file where that is above mlbvh's 4 MiB minimum, and a GPU block
//! cache of 1/8 of the file in any case) and RAM a quarter of it (or the
//! largest block, where one block is more: the small dragon), in batches of
//! 250k rays: real paging (blocks evicted, more uploads than blocks), peaks
//! within the budgets, and the same hits.

mod common;

use common::{build_temp, camera_rays, obvhs_hits, same_hits};
use glam::{Mat3, Vec3};
use mlbvh::Device;
use mlbvh::trace::{Query, TraceOptions, Tracer, agreement, random_rays};
use mlbvh::{GpuOptions, Scene, SceneBuilder};

/// Six copies of the dragon in a 3 x 2 grid, each turned differently.
fn six_dragons() -> Scene {
    let dragon = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let tris: Vec<[Vec3; 3]> =
        (0..dragon.len_kept()).map(|i| dragon.triangle(i).unwrap().1.v.map(Vec3::from_array)).collect();
    let (lo, hi) = tris.iter().flatten().fold((Vec3::MAX, Vec3::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let size = (hi - lo).max_element();
    let mut b = SceneBuilder::new();
    for k in 0..6 {
        let turn = Mat3::from_rotation_y(k as f32 * 1.1);
        let at = Vec3::new((k % 3) as f32, 0.0, (k / 3) as f32) * size * 1.05;
        let place = |v: Vec3| turn * (v - (lo + hi) * 0.5) + at;
        for t in &tris {
            b.push(place(t[0]), place(t[1]), place(t[2])).unwrap();
        }
    }
    b.finish().unwrap()
}

#[test]
#[cfg_attr(debug_assertions, ignore = "10M rays through five tracers: run it with cargo test --release")]
fn every_mesh_1m_random_and_camera_rays_in_core_and_paged() {
    let gpu_resident = common::gpu_with(GpuOptions { budget_bytes: 1 << 30, ..Default::default() })
        .map(|c| Device::Gpu(Box::new(c)));
    let mut scenes: Vec<(&str, Scene)> =
        ["bunny.obj", "clearcoat/ClearCoatTest.gltf", "dragon_vrip_res2.ply.gz", "dragon_vrip_res4.ply.gz"]
            .iter()
            .map(|m| (*m, Scene::load(common::data(&format!("good/{m}"))).unwrap()))
            .collect();
    scenes.push(("six dragons", six_dragons()));
    assert!(scenes.last().unwrap().1.len_kept() >= 1_000_000);
    for (name, scene) in &scenes {
        let f = build_temp(scene, &name.replace(['/', ' '], "_"), 4 << 20);
        let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
        let (file_bytes, blocks) = (f.header().file_len, f.header().blocks as u64);
        let eighth = file_bytes / 8;
        let gpu_paged = common::gpu_with(GpuOptions {
            budget_bytes: eighth.max(mlbvh::MIN_BUDGET_BYTES),
            ..Default::default()
        })
        .map(|c| Device::Gpu(Box::new(c)));
        let largest = f.blocks().iter().map(|e| e.length).max().unwrap();
        // A quarter of the file, or the least the tracer takes: the largest
        // block and a minimal sweep (2,140 bytes a block) with room to spare.
        let ram = (file_bytes / 4).max(largest + blocks * 4096 + (64 << 10));
        // Sweeps of at most 250k rays, paging the blocks in again.
        let paged = TraceOptions { ram_budget: ram, gpu_cache: eighth, batch: 250_000 };
        for (kind, rays) in
            [("random", random_rays(1_000_000, lo, hi, 41)), ("camera", camera_rays(1000, 1000, lo, hi))]
        {
            let theirs = obvhs_hits(scene, &rays);
            let (cpu, cs) =
                Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
                    .unwrap()
                    .trace(&rays, Query::Closest)
                    .unwrap();
            let a = agreement(&cpu, &theirs);
            assert!(a >= 0.9999, "{name} {kind}: CPU vs obvhs {a}");
            assert!(cs.hits > 0, "{name} {kind}: no hits at all");
            let (cpu_paged, cps) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), paged)
                .unwrap()
                .trace(&rays, Query::Closest)
                .unwrap();
            assert!(cpu_paged == cpu, "{name} {kind}: RAM paging changed the CPU hits");
            assert!(cps.peak_ram_bytes <= ram, "{name} {kind}: {} bytes in RAM", cps.peak_ram_bytes);
            let mut line = format!(
                "{name:28} {kind:6} {blocks:3} blocks {:7.1} MiB  obvhs/CPU {a:.6}  records {:.2}/ray, {:.1}% skipped",
                file_bytes as f64 / (1 << 20) as f64,
                cs.records as f64 / cs.rays as f64,
                100.0 * cs.records_skipped as f64 / cs.records.max(1) as f64
            );
            if let (Some(resident), Some(small)) = (&gpu_resident, &gpu_paged) {
                let (gpu, gs) = Tracer::new(&f, resident, TraceOptions::default())
                    .unwrap()
                    .trace(&rays, Query::Closest)
                    .unwrap();
                let g = agreement(&gpu, &theirs);
                assert!(g >= 0.9999, "{name} {kind}: GPU vs obvhs {g}");
                let same = same_hits(&gpu, &cpu);
                assert!(same >= 0.9999, "{name} {kind}: GPU vs CPU {same}");
                assert!(
                    gs.block_uploads <= blocks,
                    "{name} {kind}: in core, {} uploads of {blocks} blocks",
                    gs.block_uploads
                );
                let (gp, ps) = Tracer::new(&f, small, paged).unwrap().trace(&rays, Query::Closest).unwrap();
                let gpa = agreement(&gp, &theirs);
                assert!(gpa >= 0.9999, "{name} {kind}: paged GPU vs obvhs {gpa}");
                assert!(same_hits(&gp, &gpu) >= 0.9999, "{name} {kind}: GPU paging changed the hits");
                assert!(
                    ps.block_uploads > blocks && ps.gpu_evictions > 0,
                    "{name} {kind}: {} uploads of {blocks} blocks, {} evictions",
                    ps.block_uploads,
                    ps.gpu_evictions
                );
                let limit = small.gpu().unwrap().budget().limit();
                assert!(
                    ps.peak_gpu_bytes <= limit,
                    "{name} {kind}: GPU peak {} over {limit}",
                    ps.peak_gpu_bytes
                );
                assert!(ps.peak_ram_bytes <= ram, "{name} {kind}: {} bytes in RAM", ps.peak_ram_bytes);
                line += &format!(
                    "  GPU {g:.6} (same as CPU {same:.6})  paged GPU {gpa:.6}: {} uploads, {:.1} MiB read, peak {:.1} of {:.1} MiB",
                    ps.block_uploads,
                    ps.bytes_read as f64 / (1 << 20) as f64,
                    ps.peak_gpu_bytes as f64 / (1 << 20) as f64,
                    limit as f64 / (1 << 20) as f64
                );
            }
            eprintln!("{line}");
        }
    }
}
