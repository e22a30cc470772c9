//! The tracer (two-phase traversal through a `.mlbvh`) on the CPU and on
//! the GPU: against obvhs and each other, paging through small budgets,
//! blocks kept on the GPU between calls, rays and hits in the caller's GPU
//! buffers, invalid rays, budgets refused up front, and a corrupt block.
//! The full sweep over every mesh at 1M rays is `tests/acceptance.rs`.

mod common;

use common::{build_temp, camera_rays, obvhs_hits, same_hits};
use glam::Vec3;
use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::format::MlbvhFile;
use mlbvh::trace::{Hit, Query, Ray, TraceOptions, Tracer, agreement, random_rays};
use mlbvh::{Device, NoProgress};
use mlbvh::{GpuOptions, Scene};

fn build(scene: &Scene, name: &str) -> MlbvhFile {
    build_temp(scene, name, 4 << 20)
}

fn scene_box(f: &MlbvhFile) -> (Vec3, Vec3) {
    (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max))
}

fn gpu_device(budget: u64) -> Option<Device> {
    common::gpu_with(GpuOptions { budget_bytes: budget, ..Default::default() })
        .map(|c| Device::Gpu(Box::new(c)))
}

#[test]
fn cpu_tracer_agrees_with_obvhs_in_core_and_paging() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "dragon");
    let (lo, hi) = scene_box(&f);
    let blocks = f.header().blocks as u64;
    assert!(blocks >= 8);
    for (kind, rays) in
        [("random", random_rays(200_000, lo, hi, 5)), ("camera", camera_rays(400, 400, lo, hi))]
    {
        let theirs = obvhs_hits(&scene, &rays);
        let (hits, stats) =
            Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
                .unwrap()
                .trace(&rays, Query::Closest)
                .unwrap();
        let a = agreement(&hits, &theirs);
        assert!(a >= 0.9999, "{kind}: agreement {a}");
        assert!(stats.hits > 1000, "{kind}: {} hits", stats.hits);
        assert_eq!(stats.block_reads, stats.beams, "{kind}: in core every block is read once");
        // A quarter of the file in RAM and small batches: blocks are read again.
        let file_bytes = f.header().file_len;
        let paged = TraceOptions { ram_budget: file_bytes / 4, batch: 20_000, ..Default::default() };
        let (hits2, s2) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), paged)
            .unwrap()
            .trace(&rays, Query::Closest)
            .unwrap();
        assert!(hits2 == hits, "{kind}: paging changed the hits");
        assert!(s2.block_reads > blocks, "{kind}: {} reads of {blocks} blocks", s2.block_reads);
        assert!(s2.peak_ram_bytes <= file_bytes / 4, "{kind}: {} bytes in RAM", s2.peak_ram_bytes);
        // Any hit: occluded exactly when the closest-hit query hits.
        let (any, _) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
            .unwrap()
            .trace(&rays, Query::Any)
            .unwrap();
        assert!(
            any.iter().zip(&hits).all(|(a, c)| a.is_hit() == c.is_hit()),
            "{kind}: any-hit occlusion differs"
        );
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
    let bad = [
        Ray::new(Vec3::NAN, Vec3::Z, 0.0, 1.0),
        Ray::new(Vec3::ZERO, Vec3::ZERO, 0.0, 1.0),
        Ray::new(Vec3::ZERO, Vec3::X, 2.0, 1.0),
    ];
    let rays = [good, bad[0], bad[1], bad[2]];
    let (hits, stats) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
        .unwrap()
        .trace(&rays, Query::Closest)
        .unwrap();
    assert_eq!(stats.invalid_rays, 3);
    assert!(hits[1..].iter().all(|h| *h == Hit::MISS));
    let e = Tracer::new(
        &f,
        &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES),
        TraceOptions { ram_budget: 10, ..Default::default() },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("RAM budget"), "{e}");
    let Some(gpu) = gpu_device(64 << 20) else { return };
    let (ghits, gs) =
        Tracer::new(&f, &gpu, TraceOptions::default()).unwrap().trace(&rays, Query::Closest).unwrap();
    assert_eq!(gs.invalid_rays, 3, "counted on the GPU");
    assert_eq!(ghits, hits);
}

/// Directions at the ends of f32's range: subnormal components read as 0
/// (a GPU may flush them), so a direction that is all subnormal is an
/// invalid ray and one with a subnormal component traces as if it were 0;
/// a component past `MAX_DIR` is invalid. No hit is ever at t = +inf, and
/// both backends agree.
#[test]
fn subnormal_and_huge_directions_trace_alike_on_both_backends() {
    let scene = Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap();
    let f = build(&scene, "subnormal");
    let (lo, hi) = scene_box(&f);
    let c = (lo + hi) * 0.5;
    let tiny = f32::from_bits(1) * 7.0; // subnormal
    let base = random_rays(2_000, lo, hi, 41);
    let mut rays = Vec::new();
    for r in &base {
        let d = r.dir();
        rays.push(Ray::new(c, Vec3::new(tiny, 0.0, -tiny), 0.0, f32::INFINITY)); // all subnormal: invalid
        rays.push(Ray::new(r.origin(), Vec3::new(d.x, tiny, d.z), 0.0, f32::INFINITY)); // as (d.x, 0, d.z)
        rays.push(Ray::new(r.origin(), Vec3::new(d.x, 0.0, d.z), 0.0, f32::INFINITY));
        rays.push(Ray::new(r.origin(), d * 1e35, 0.0, f32::INFINITY)); // past MAX_DIR: invalid
        rays.push(Ray::new(r.origin(), d * 1e25, 0.0, f32::INFINITY)); // big but fine
        rays.push(Ray::new(r.origin(), d * 1e-35, 0.0, f32::INFINITY)); // small, normal: fine
    }
    let (hits, stats) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
        .unwrap()
        .trace(&rays, Query::Closest)
        .unwrap();
    assert!(hits.iter().all(|h| !h.is_hit() || h.t.is_finite()), "a hit at a non-finite t");
    assert_eq!(stats.invalid_rays, 2 * base.len() as u64);
    for (k, g) in hits.chunks(6).enumerate() {
        assert_eq!(g[0], Hit::MISS);
        assert_eq!(g[1], g[2], "ray {k}: a subnormal component is not read as 0");
        assert_eq!(g[3], Hit::MISS);
    }
    assert!(hits.chunks(6).filter(|g| g[4].is_hit() && g[5].is_hit()).count() > 100);
    let Some(gpu) = gpu_device(64 << 20) else { return };
    let (ghits, gs) =
        Tracer::new(&f, &gpu, TraceOptions::default()).unwrap().trace(&rays, Query::Closest).unwrap();
    assert_eq!(gs.invalid_rays, stats.invalid_rays);
    assert!(ghits == hits, "the GPU differs from the CPU");
}

/// A sweep's records live in host RAM (CPU tracer, and the GPU's
/// host-clustered sweeps): a sweep is cut where they would pass the RAM
/// budget, so rays that enter many blocks cannot make it blow up memory.
/// The hits do not change.
#[test]
fn batches_are_cut_where_their_records_pass_the_ram_budget() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    // Morton blocks: rays enter more of them than of SAH-cut ones, enough
    // records for several batches.
    let mut options = mlbvh::builder::file::BuildOptions::default();
    options.blocks.cut = mlbvh::builder::cut::Cut::Morton;
    let f = common::build_temp_with(&scene, "records", 4 << 20, &options);
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(1_000_000, lo, hi, 43);
    let largest = f.blocks().iter().map(|b| b.length).max().unwrap();
    let roomy = TraceOptions { ram_budget: 1 << 30, ..Default::default() };
    // Room for the largest block, one read ahead and 2 MiB of sweep.
    let tight = TraceOptions { ram_budget: 2 * largest + (2 << 20), ..Default::default() };
    let cap = (16 << 20) / 16;
    let (want, s1) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), roomy)
        .unwrap()
        .trace(&rays, Query::Closest)
        .unwrap();
    assert_eq!(s1.batches, 1);
    let (hits, s2) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), tight)
        .unwrap()
        .trace(&rays, Query::Closest)
        .unwrap();
    assert!(hits == want, "cutting batches changed the hits");
    assert!(s2.records > cap + cap / 2, "too few records to test: {}", s2.records);
    assert!(
        s2.batches >= s2.records / (2 * cap),
        "{} batches for {} records at a cap of {cap}",
        s2.batches,
        s2.records
    );
    assert!(s2.batches > 1, "{} batches for {} records at a cap of {cap}", s2.batches, s2.records);
    // On a small GPU budget, batches are clustered on the host, and cut
    // the same way; a second call finds blocks resident from the first.
    let Some(gpu) = gpu_device(4 << 20) else { return };
    let mut tracer = Tracer::new(&f, &gpu, tight).unwrap();
    for _ in 0..2 {
        let (ghits, gs) = tracer.trace(&rays, Query::Closest).unwrap();
        assert!(ghits == want, "the GPU's cut batches changed the hits");
        assert!(gs.batches > 1, "GPU: {} batches", gs.batches);
        eprintln!(
            "{} records at a cap of {cap}: CPU {} batches, GPU {} batches",
            s2.records, s2.batches, gs.batches
        );
    }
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
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(20_000, lo, hi, 9);
    let mut devices = vec![Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES)];
    devices.extend(gpu_device(64 << 20));
    for device in &devices {
        match Tracer::new(&f, device, TraceOptions::default()).unwrap().trace(&rays, Query::Closest) {
            Err(mlbvh::Error::CorruptBlock { block, .. }) => assert_eq!(block, 2, "{}", device.name()),
            other => {
                panic!("{}: expected a corrupt-block error, got {:?}", device.name(), other.map(|(_, s)| s))
            }
        }
    }
}

/// The WGSL tracer against the CPU twin and obvhs, closest and any hit,
/// with blocks paged through a RAM budget of a quarter of the file.
#[test]
fn gpu_tracer_agrees_with_cpu_and_obvhs() {
    let Some(gpu) = gpu_device(256 << 20) else { return };
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "gpu");
    let (lo, hi) = scene_box(&f);
    let blocks = f.header().blocks as u64;
    for (kind, rays) in
        [("random", random_rays(100_000, lo, hi, 17)), ("camera", camera_rays(256, 256, lo, hi))]
    {
        let theirs = obvhs_hits(&scene, &rays);
        let opts = TraceOptions { ram_budget: f.header().file_len / 4, batch: 40_000, gpu_cache: 0 };
        let (cpu, _) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), opts)
            .unwrap()
            .trace(&rays, Query::Closest)
            .unwrap();
        let mut tracer = Tracer::new(&f, &gpu, opts).unwrap();
        let (hits, gs) = tracer.trace(&rays, Query::Closest).unwrap();
        let a = agreement(&hits, &theirs);
        assert!(a >= 0.9999, "{kind}: GPU vs obvhs agreement {a}");
        let same = same_hits(&hits, &cpu);
        assert!(same >= 0.9999, "{kind}: GPU vs CPU {same}");
        assert!(gs.block_uploads > blocks, "{kind}: {} uploads of {blocks} blocks", gs.block_uploads);
        assert!(gs.peak_gpu_bytes <= 256 << 20);
        assert_eq!(
            gs.hits,
            cpu.iter().filter(|h| h.is_hit()).count() as u64,
            "{kind}: hits counted on the GPU"
        );
        let (any, _) = tracer.trace(&rays, Query::Any).unwrap();
        assert!(
            any.iter().zip(&cpu).all(|(a, c)| a.is_hit() == c.is_hit()),
            "{kind}: GPU any-hit occlusion differs"
        );
        eprintln!(
            "{kind}: GPU agreement with obvhs {a:.6}, with CPU {same:.6}; {} records, {} skipped, {} uploads",
            gs.records, gs.records_skipped, gs.block_uploads
        );
    }
}

/// With room, blocks stay on the GPU between calls: a second trace
/// uploads nothing. A GPU cache of 1/8 of the file pages instead.
#[test]
fn gpu_blocks_stay_resident_between_calls() {
    let Some(gpu) = gpu_device(256 << 20) else { return };
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "resident");
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(50_000, lo, hi, 29);
    let mut tracer = Tracer::new(&f, &gpu, TraceOptions::default()).unwrap();
    let (first, s1) = tracer.trace(&rays, Query::Closest).unwrap();
    assert_eq!(s1.block_uploads, s1.beams);
    assert_eq!(tracer.resident_blocks() as u64, s1.beams);
    let (second, s2) = tracer.trace(&rays, Query::Closest).unwrap();
    assert_eq!((s2.block_uploads, s2.block_reads), (0, 0), "resident blocks were uploaded again");
    assert_eq!(s2.resident_beams, s2.beams);
    assert_eq!(first, second);
    let cap = f.header().file_len / 8;
    let opts = TraceOptions { batch: 5_000, gpu_cache: cap, ..Default::default() };
    let (paged, s3) = Tracer::new(&f, &gpu, opts).unwrap().trace(&rays, Query::Closest).unwrap();
    assert!(s3.block_uploads > f.header().blocks as u64, "{} uploads", s3.block_uploads);
    assert!(s3.resident_beams > 0, "resident blocks should go first");
    assert_eq!(paged, first);
}

/// A small GPU budget: host rays that need several GPU-sized pieces are
/// clustered on the host, so each block is paged in once for the batch;
/// hits stay the same and the budget holds. A budget below the largest
/// block is refused up front.
#[test]
fn gpu_tracer_pages_each_block_once_a_batch_within_a_small_budget() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "budget");
    let (lo, hi) = scene_box(&f);
    let blocks = f.header().blocks as u64;
    let rays = random_rays(200_000, lo, hi, 23);
    let (cpu, _) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
        .unwrap()
        .trace(&rays, Query::Closest)
        .unwrap();
    let Some(gpu) = gpu_device(6 << 20) else { return };
    // Less than the file, but room for the rays, hits and records of one
    // sweep of them all (some 56 B a ray).
    let ram_budget = 14 << 20;
    assert!(ram_budget < f.header().file_len);
    let mut tracer = Tracer::new(&f, &gpu, TraceOptions { ram_budget, ..Default::default() }).unwrap();
    let (hits, s) = tracer.trace(&rays, Query::Closest).unwrap();
    assert_eq!(s.batches, 1, "one batch, clustered on the host");
    assert_eq!(
        (s.beams, s.block_uploads, s.block_reads),
        (blocks, blocks, blocks),
        "each block paged in once"
    );
    assert!(
        s.gpu_evictions > 0 && tracer.resident_blocks() < blocks as usize,
        "the blocks cannot all stay on the GPU"
    );
    assert!(s.peak_gpu_bytes <= 6 << 20, "peak {}", s.peak_gpu_bytes);
    assert!(s.peak_ram_bytes <= ram_budget, "RAM peak {}", s.peak_ram_bytes);
    assert_eq!(hits, cpu, "clustering on the host changed the hits");
    assert_eq!(s.hits, cpu.iter().filter(|h| h.is_hit()).count() as u64);
    let (any, sa) = tracer.trace(&rays, Query::Any).unwrap();
    assert!(any.iter().zip(&cpu).all(|(a, c)| a.is_hit() == c.is_hit()), "any-hit occlusion differs");
    assert!(sa.records_skipped > s.records_skipped, "any hit skips the records of occluded rays");
    // Smaller batches: the blocks are paged in again for each.
    drop(tracer);
    let mut small = Tracer::new(&f, &gpu, TraceOptions { batch: 50_000, ..Default::default() }).unwrap();
    let (again, s2) = small.trace(&rays, Query::Closest).unwrap();
    assert_eq!(s2.batches, 4);
    assert!(s2.block_uploads > blocks, "{} uploads", s2.block_uploads);
    assert_eq!(again, cpu);
    // The bunny as one 5.9 MB block cannot trace within 4 MiB.
    let out = std::env::temp_dir().join(format!("mlbvh-trace-{}-oneblock.mlbvh", std::process::id()));
    let one = BuildOptions::default();
    build_file(
        &Device::cpu(64 << 20),
        &Scene::load(common::data("good/bunny.obj")).unwrap(),
        &one,
        &out,
        &NoProgress,
    )
    .unwrap();
    let big = MlbvhFile::open(&out).unwrap();
    assert!(big.blocks()[0].length > 4 << 20);
    let tiny = gpu_device(4 << 20).unwrap();
    let e = Tracer::new(&big, &tiny, TraceOptions::default()).err().unwrap();
    assert!(e.to_string().contains("largest block"), "{e}");
    assert_eq!(tiny.gpu().unwrap().budget().peak(), 0, "refused before allocating");
}

/// Rays and hits in the caller's buffers on the caller's device: the same
/// hits as host rays, in batches that start part-way into the buffers.
#[test]
fn gpu_tracer_traces_caller_buffers_without_a_host_round_trip() {
    use wgpu::util::DeviceExt;
    let Some(ctx) = common::gpu_with(GpuOptions::default()) else { return };
    // The caller's device and queue, wrapped the way a renderer would.
    let (dev, queue) = (ctx.device().clone(), ctx.queue().clone());
    let theirs = mlbvh::GpuContext::from_device(
        dev.clone(),
        queue.clone(),
        GpuOptions { budget_bytes: 32 << 20, ..Default::default() },
    )
    .unwrap();
    let gpu = Device::Gpu(Box::new(theirs));
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "buffers");
    let (lo, hi) = scene_box(&f);
    let mut rays = random_rays(30_001, lo, hi, 31);
    rays[7].origin[0] = f32::NAN;
    let rays_buf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("rays"),
        contents: bytemuck::cast_slice(&rays),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let size = 16 * rays.len() as u64 + 64;
    let hits_buf = dev.create_buffer(&wgpu::BufferDescriptor {
        label: Some("hits"),
        size,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    let opts = TraceOptions { batch: 4_000, ..Default::default() };
    let mut tracer = Tracer::new(&f, &gpu, opts).unwrap();
    let stats = tracer.trace_buffers(&rays_buf, &hits_buf, rays.len() as u64, Query::Closest).unwrap();
    let (host, hs) = tracer.trace(&rays, Query::Closest).unwrap();
    assert!(stats.beams > f.header().blocks as u64, "several batches: {} beams", stats.beams);
    assert_eq!((stats.rays, stats.hits, stats.invalid_rays), (hs.rays, hs.hits, 1));
    // Read the caller's hit buffer back (the test's own round trip).
    let read = dev.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut enc = dev.create_command_encoder(&Default::default());
    enc.copy_buffer_to_buffer(&hits_buf, 0, &read, 0, size);
    queue.submit([enc.finish()]);
    read.slice(..).map_async(wgpu::MapMode::Read, |r| r.unwrap());
    dev.poll(wgpu::PollType::Wait { submission_index: None, timeout: None }).unwrap();
    let got: Vec<Hit> =
        bytemuck::pod_collect_to_vec(&read.slice(..).get_mapped_range().unwrap()[..16 * rays.len()]);
    assert_eq!(got, host);
    // On the smallest budget, in several batches, device rays stay on the
    // GPU (never clustered on the host), with the same hits.
    let tight = mlbvh::GpuContext::from_device(
        dev.clone(),
        queue.clone(),
        GpuOptions { budget_bytes: 4 << 20, ..Default::default() },
    )
    .unwrap();
    let tight = Device::Gpu(Box::new(tight));
    let mut t2 = Tracer::new(&f, &tight, TraceOptions { batch: 8_000, ..Default::default() }).unwrap();
    let s2 = t2.trace_buffers(&rays_buf, &hits_buf, rays.len() as u64, Query::Closest).unwrap();
    assert!(
        s2.batches > 1 && s2.peak_gpu_bytes <= 4 << 20,
        "{} batches, peak {}",
        s2.batches,
        s2.peak_gpu_bytes
    );
    let mut enc = dev.create_command_encoder(&Default::default());
    read.unmap();
    enc.copy_buffer_to_buffer(&hits_buf, 0, &read, 0, size);
    queue.submit([enc.finish()]);
    read.slice(..).map_async(wgpu::MapMode::Read, |r| r.unwrap());
    dev.poll(wgpu::PollType::Wait { submission_index: None, timeout: None }).unwrap();
    let got2: Vec<Hit> =
        bytemuck::pod_collect_to_vec(&read.slice(..).get_mapped_range().unwrap()[..16 * rays.len()]);
    assert_eq!(got2, host);
    // Misuse is refused with a line naming the problem.
    let e = tracer.trace_buffers(&rays_buf, &hits_buf, rays.len() as u64 + 100, Query::Closest).unwrap_err();
    assert!(e.to_string().contains("ray buffer holds"), "{e}");
    let e = tracer.trace_buffers(&rays_buf, &read, 10, Query::Closest).unwrap_err();
    assert!(e.to_string().contains("STORAGE"), "{e}");
    let e = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), opts)
        .unwrap()
        .trace_buffers(&rays_buf, &hits_buf, 10, Query::Closest)
        .unwrap_err();
    assert!(e.to_string().contains("needs a GPU"), "{e}");
}

/// The leaves a ray's stack walk of the top tree reaches.
fn stack_walk(top: &[mlbvh::bvh::Node], r: &Ray) -> Vec<(u32, u32)> {
    let mut out = Vec::new();
    let mut stack = if top.is_empty() { vec![] } else { vec![0usize] };
    while let Some(n) = stack.pop() {
        let node = &top[n];
        let Some(te) = mlbvh::trace::ray_box(
            r.origin(),
            r.dir().recip(),
            r.tmin,
            r.tmax,
            Vec3::from_array(node.min),
            Vec3::from_array(node.max),
        ) else {
            continue;
        };
        if node.is_leaf() {
            out.push((node.first, te.to_bits()));
        } else {
            stack.extend([node.first as usize, node.first as usize + 1]);
        }
    }
    out.sort();
    out
}

/// The same through the threaded top tree, as the tracers walk it.
fn threaded_walk(top: &[mlbvh::trace::TopThread], r: &Ray) -> Vec<(u32, u32)> {
    let mut out = Vec::new();
    let mut k = 0;
    while let Some(node) = top.get(k) {
        match mlbvh::trace::ray_box(
            r.origin(),
            r.dir().recip(),
            r.tmin,
            r.tmax,
            Vec3::from_array(node.min),
            Vec3::from_array(node.max),
        ) {
            None => k = node.escape as usize,
            Some(te) if node.block != u32::MAX => {
                out.push((node.block, te.to_bits()));
                k = node.escape as usize;
            }
            Some(_) => k += 1,
        }
    }
    out.sort();
    out
}

/// The threaded top tree reaches exactly the blocks (and entry distances)
/// of a stack walk, on a real top tree and on a chain 200 levels deep
/// (deeper than any traversal stack).
#[test]
fn the_threaded_top_tree_matches_a_stack_walk_at_any_depth() {
    use mlbvh::bvh::Node;
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let f = build(&scene, "thread");
    let (lo, hi) = scene_box(&f);
    let mut chain = Vec::new();
    for k in 0..200u32 {
        let s = 1.0 + k as f32 * 0.01;
        chain.push(Node { min: [-s; 3], first: 2 * k + 1, max: [s; 3], count: 0 });
        chain.push(Node { min: [k as f32 * 0.001; 3], first: k, max: [1.0; 3], count: 1 });
    }
    chain.push(Node { min: [0.0; 3], first: 200, max: [0.5; 3], count: 1 });
    // Children of inner node 2k are 2k+1 (a leaf) and 2k+2 (the next inner node).
    for (top, rays) in [
        (f.top().to_vec(), random_rays(20_000, lo, hi, 37)),
        (chain, random_rays(2_000, Vec3::splat(-0.5), Vec3::splat(1.5), 39)),
    ] {
        let threaded = mlbvh::trace::thread_top(&top);
        assert_eq!(threaded.len(), top.len());
        // Depth-first order, escapes just past each subtree.
        fn dfs(top: &[Node], n: usize, out: &mut Vec<(usize, u32)>) {
            let at = out.len();
            out.push((n, 0));
            if !top[n].is_leaf() {
                dfs(top, top[n].first as usize, out);
                dfs(top, top[n].first as usize + 1, out);
            }
            out[at].1 = out.len() as u32;
        }
        let mut order = Vec::new();
        dfs(&top, 0, &mut order);
        for (t, &(n, escape)) in threaded.iter().zip(&order) {
            assert_eq!((t.min, t.max, t.escape), (top[n].min, top[n].max, escape));
            assert_eq!(t.block, if top[n].is_leaf() { top[n].first } else { u32::MAX });
        }
        let mut reached = 0;
        for r in &rays {
            let want = stack_walk(&top, r);
            assert_eq!(threaded_walk(&threaded, r), want);
            reached += want.len();
        }
        assert!(reached > rays.len(), "the rays should reach blocks: {reached}");
    }
}

/// Progress is reported per beam, ending at every ray, on both backends.
#[test]
fn tracing_reports_progress_up_to_every_ray() {
    struct Seen(std::cell::RefCell<Vec<(u64, u64)>>);
    impl mlbvh::Progress for Seen {
        fn update(&self, stage: &'static str, done: u64, total: u64) {
            assert_eq!(stage, "trace");
            self.0.borrow_mut().push((done, total));
        }
    }
    let f = build(&Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap(), "progress");
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(30_000, lo, hi, 43);
    let mut devices = vec![Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES)];
    devices.extend(gpu_device(64 << 20));
    for device in &devices {
        let seen = Seen(Default::default());
        let opts = TraceOptions { batch: 10_000, ..Default::default() };
        Tracer::new(&f, device, opts).unwrap().with_progress(&seen).trace(&rays, Query::Closest).unwrap();
        let v = seen.0.borrow();
        assert!(v.len() >= 3, "{}: {} reports", device.name(), v.len());
        assert!(
            v.windows(2).all(|w| w[0].0 <= w[1].0) && v.iter().all(|&(_, t)| t == 30_000),
            "{}: {v:?}",
            device.name()
        );
        assert_eq!(v.last().unwrap().0, 30_000, "{}", device.name());
    }
}

/// Every buffer stays within one binding: with bindings capped at 1 MiB,
/// 100k rays (3.2 MB of rays) go in batches, and the hits stay the same.
#[test]
fn gpu_batches_fit_one_binding() {
    let Some(ctx) = common::gpu_with(GpuOptions {
        budget_bytes: 256 << 20,
        max_binding_bytes: Some(1 << 20),
        ..Default::default()
    }) else {
        return;
    };
    let gpu = Device::Gpu(Box::new(ctx));
    let f = build(&Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap(), "binding");
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(100_000, lo, hi, 47);
    let (cpu, _) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
        .unwrap()
        .trace(&rays, Query::Closest)
        .unwrap();
    let (hits, s) =
        Tracer::new(&f, &gpu, TraceOptions::default()).unwrap().trace(&rays, Query::Closest).unwrap();
    assert!(s.batches >= 4, "{} batches", s.batches);
    assert!(s.peak_gpu_bytes <= 256 << 20);
    assert_eq!(hits, cpu);
}

/// A ray file that is not a whole number of rays, and a folder given as a
/// ray file, are refused as `Error::RayFile` naming the path; whole rays
/// read back as written.
#[test]
fn ray_files_are_read_whole_or_refused_as_ray_file_errors() {
    let dir = std::env::temp_dir().join(format!("mlbvh-trace-rayfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rays = random_rays(100, Vec3::ZERO, Vec3::ONE, 3);
    let path = dir.join("rays.bin");
    std::fs::write(&path, bytemuck::cast_slice::<Ray, u8>(&rays)).unwrap();
    assert_eq!(mlbvh::trace::read_rays(&path).unwrap(), rays);
    let mut bytes = std::fs::read(&path).unwrap();
    bytes.push(0);
    std::fs::write(&path, &bytes).unwrap();
    for p in [&path, &dir] {
        match mlbvh::trace::read_rays(p) {
            Err(mlbvh::Error::RayFile { path: got, what }) => assert_eq!(&got, p, "{what}"),
            other => panic!("{}: {other:?}", p.display()),
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
