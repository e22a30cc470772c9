//! The CPU tracer (two-phase traversal through a `.mlbvh`) against obvhs:
//! random and camera rays, in core and paging through a small RAM budget,
//! closest and any hit, and a corrupt block.

mod common;

use glam::{Vec3, Vec3A};
use mlbvh::build::file::{BuildOptions, build_file};
use mlbvh::build::{BlockOptions, Device, NoProgress};
use mlbvh::format::MlbvhFile;
use mlbvh::trace::cpu::{TraceOptions, trace};
use mlbvh::trace::{Hit, Query, Ray, agreement, random_rays};
use mlbvh::{Scene, TriangleSource};
use obvhs::ray::Ray as ORay;

fn camera_rays(w: usize, h: usize, lo: Vec3, hi: Vec3) -> Vec<Ray> {
    mlbvh::trace::pinhole_rays(w, h, mlbvh::trace::framing_eye(lo, hi), (lo + hi) * 0.5, 45.0)
}

fn obvhs_hits(scene: &Scene, rays: &[Ray]) -> Vec<(f32, u32)> {
    let (mut tris, mut ids) = (Vec::new(), Vec::new());
    scene
        .for_each_chunk(&mut |c| {
            tris.extend(c.triangles.iter().map(|t| obvhs::triangle::Triangle {
                v0: Vec3A::from_array(t.v[0]),
                v1: Vec3A::from_array(t.v[1]),
                v2: Vec3A::from_array(t.v[2]),
            }));
            ids.extend_from_slice(c.ids);
            Ok(())
        })
        .unwrap();
    let bvh = obvhs::bvh2::builder::build_bvh2_from_tris(&tris, obvhs::BvhBuildParams::medium_build(), &mut Default::default());
    rays.iter()
        .map(|r| {
            let mut hit = obvhs::ray::RayHit::none();
            let ray = ORay::new(Vec3A::from(r.origin()), Vec3A::from(r.dir()), r.tmin, r.tmax);
            bvh.ray_traverse(ray, &mut hit, |ray, i| tris[bvh.primitive_indices[i] as usize].intersect(ray));
            if hit.t < f32::INFINITY { (hit.t, ids[bvh.primitive_indices[hit.primitive_id as usize] as usize]) } else { (f32::INFINITY, u32::MAX) }
        })
        .collect()
}

fn build(scene: &Scene, name: &str) -> MlbvhFile {
    let out = std::env::temp_dir().join(format!("mlbvh-trace-{}-{name}.mlbvh", std::process::id()));
    let options = BuildOptions { blocks: BlockOptions { gpu_budget: 4 << 20, ..Default::default() }, ..Default::default() };
    build_file(&Device::Cpu, scene, &options, &out, &NoProgress).unwrap();
    MlbvhFile::open(&out).unwrap()
}

#[test]
fn cpu_tracer_agrees_with_obvhs_in_core_and_paging() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "dragon");
    let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
    let blocks = f.header().blocks as u64;
    assert!(blocks >= 8);
    for (kind, rays) in [("random", random_rays(200_000, lo, hi, 5)), ("camera", camera_rays(400, 400, lo, hi))] {
        let theirs = obvhs_hits(&scene, &rays);
        let (hits, stats) = trace(&f, &rays, &TraceOptions::default()).unwrap();
        let a = agreement(&hits, &theirs);
        assert!(a >= 0.9999, "{kind}: agreement {a}");
        assert!(stats.hits > 1000, "{kind}: {} hits", stats.hits);
        assert_eq!(stats.block_reads, blocks.min(stats.block_reads), "{kind}: in core every block is read once");
        // A quarter of the file in RAM and small batches: blocks are read again.
        let file_bytes = f.header().file_len;
        let paged = TraceOptions { ram_budget: file_bytes / 4, batch: 20_000, ..Default::default() };
        let (hits2, s2) = trace(&f, &rays, &paged).unwrap();
        assert!(hits2 == hits, "{kind}: paging changed the hits");
        assert!(s2.block_reads > blocks, "{kind}: {} reads of {blocks} blocks", s2.block_reads);
        // Any hit: occluded exactly when the closest-hit query hits.
        let (any, _) = trace(&f, &rays, &TraceOptions { query: Query::Any, ..Default::default() }).unwrap();
        assert!(any.iter().zip(&hits).all(|(a, c)| a.is_hit() == c.is_hit()), "{kind}: any-hit occlusion differs");
        eprintln!(
            "{kind}: {} rays, {} hits, agreement {a:.6}, {} records ({} skipped), paging: {} block reads of {blocks}, {} bytes",
            stats.rays, stats.hits, stats.records, stats.records_skipped, s2.block_reads, s2.bytes_read
        );
    }
}

#[test]
fn invalid_rays_are_counted_misses_and_budgets_are_checked() {
    let scene = Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap();
    let f = build(&scene, "small");
    let good = Ray::new(Vec3::new(0.0, 0.1, 1.0), Vec3::NEG_Z, 0.0, f32::INFINITY);
    let rays = [good, Ray::new(Vec3::NAN, Vec3::Z, 0.0, 1.0), Ray::new(Vec3::ZERO, Vec3::ZERO, 0.0, 1.0), Ray::new(Vec3::ZERO, Vec3::X, 2.0, 1.0)];
    let (hits, stats) = trace(&f, &rays, &TraceOptions::default()).unwrap();
    assert_eq!(stats.invalid_rays, 3);
    assert!(hits[1..].iter().all(|h| *h == Hit::MISS));
    let e = trace(&f, &rays, &TraceOptions { ram_budget: 10, ..Default::default() }).unwrap_err();
    assert!(e.to_string().contains("RAM budget"), "{e}");
}

#[test]
fn a_corrupt_block_is_an_error_naming_it_not_wrong_hits() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "corrupt");
    let path = f.path().to_path_buf();
    let e = f.blocks()[2];
    drop(f);
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[(e.offset + 100) as usize] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    let f = MlbvhFile::open(&path).unwrap();
    let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
    match trace(&f, &random_rays(20_000, lo, hi, 9), &TraceOptions::default()) {
        Err(mlbvh::Error::CorruptBlock { block, .. }) => assert_eq!(block, 2),
        other => panic!("expected a corrupt-block error, got {:?}", other.map(|(_, s)| s)),
    }
}

/// The WGSL tracer against the CPU twin and obvhs, closest and any hit,
/// with blocks paged through a RAM budget of a quarter of the file.
#[test]
fn gpu_tracer_agrees_with_cpu_and_obvhs() {
    let Some(ctx) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 256 << 20, ..Default::default() }) else { return };
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "gpu");
    let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
    let blocks = f.header().blocks as u64;
    for (kind, rays) in [("random", random_rays(100_000, lo, hi, 17)), ("camera", camera_rays(256, 256, lo, hi))] {
        let theirs = obvhs_hits(&scene, &rays);
        let opts = TraceOptions { ram_budget: f.header().file_len / 4, batch: 40_000, ..Default::default() };
        let (cpu, _) = trace(&f, &rays, &opts).unwrap();
        let (gpu, gs) = mlbvh::trace::gpu::trace(&ctx, &f, &rays, &opts).unwrap();
        let a = agreement(&gpu, &theirs);
        assert!(a >= 0.9999, "{kind}: GPU vs obvhs agreement {a}");
        let same = gpu.iter().zip(&cpu).filter(|(g, c)| g.tri == c.tri && (!c.is_hit() || (g.t - c.t).abs() <= 1e-5 * c.t.abs())).count();
        assert!(same as f64 >= 0.9999 * rays.len() as f64, "{kind}: GPU vs CPU {same} of {}", rays.len());
        assert!(gs.block_uploads > blocks, "{kind}: {} uploads of {blocks} blocks", gs.block_uploads);
        assert!(ctx.budget().peak() <= 256 << 20);
        let any_opts = TraceOptions { query: Query::Any, ..opts };
        let (any, _) = mlbvh::trace::gpu::trace(&ctx, &f, &rays, &any_opts).unwrap();
        assert!(any.iter().zip(&cpu).all(|(a, c)| a.is_hit() == c.is_hit()), "{kind}: GPU any-hit occlusion differs");
        eprintln!("{kind}: GPU agreement with obvhs {a:.6}, with CPU {same}/{}; {} records, {} skipped, {} uploads", rays.len(), gs.records, gs.records_skipped, gs.block_uploads);
    }
}

/// A small GPU budget: batches shrink to fit, hits stay the same, the
/// budget holds; a budget below the largest block is refused up front.
#[test]
fn gpu_tracer_shrinks_batches_to_the_budget() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "budget");
    let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
    let rays = random_rays(60_000, lo, hi, 23);
    let (cpu, _) = trace(&f, &rays, &TraceOptions::default()).unwrap();
    let Some(ctx) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 6 << 20, ..Default::default() }) else { return };
    let (gpu, s) = mlbvh::trace::gpu::trace(&ctx, &f, &rays, &TraceOptions::default()).unwrap();
    assert!(s.batch_retries > 0, "the batch should have shrunk");
    assert!(ctx.budget().peak() <= 6 << 20, "peak {}", ctx.budget().peak());
    assert!(gpu.iter().zip(&cpu).all(|(g, c)| g.tri == c.tri), "hits changed with the batch size");
    // The bunny as one 5.9 MB block cannot trace within 4 MiB.
    let out = std::env::temp_dir().join(format!("mlbvh-trace-{}-oneblock.mlbvh", std::process::id()));
    let one = BuildOptions { blocks: BlockOptions { gpu_budget: 64 << 20, ..Default::default() }, ..Default::default() };
    build_file(&Device::Cpu, &Scene::load(common::data("good/bunny.obj")).unwrap(), &one, &out, &NoProgress).unwrap();
    let big = MlbvhFile::open(&out).unwrap();
    assert!(big.blocks()[0].length > 4 << 20);
    let tiny = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 4 << 20, ..Default::default() }).unwrap();
    let e = mlbvh::trace::gpu::trace(&tiny, &big, &rays[..10], &TraceOptions::default()).unwrap_err();
    assert!(e.to_string().contains("largest block"), "{e}");
    assert_eq!(tiny.budget().peak(), 0, "refused before allocating");
}
