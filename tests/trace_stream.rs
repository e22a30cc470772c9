//! Streamed tracing within a RAM budget (issue 11): rays pulled from a
//! source and hits handed over in ray order, everything the tracer holds
//! within `TraceOptions::ram_budget`, each block read about once a sweep,
//! and the same hits as an unbounded trace, on the CPU and the GPU.

mod common;

use glam::Vec3;
use mlbvh::format::MlbvhFile;
use mlbvh::trace::{Hit, Query, Ray, RayIter, RaySource, TraceOptions, TraceStats, Tracer, random_rays};
use mlbvh::{Device, GpuOptions, Scene};

/// The bundled dragon cut for a 4 MiB GPU: a 16 MB file of 40 blocks.
fn dragon(name: &str) -> MlbvhFile {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    common::build_temp(&scene, name, 4 << 20)
}

fn scene_box(f: &MlbvhFile) -> (Vec3, Vec3) {
    (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max))
}

fn largest(f: &MlbvhFile) -> u64 {
    f.blocks().iter().map(|b| b.length).max().unwrap()
}

fn devices(gpu_budget: u64) -> Vec<Device> {
    let mut d = vec![Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES)];
    d.extend(
        common::gpu_with(GpuOptions { budget_bytes: gpu_budget, ..Default::default() })
            .map(|c| Device::Gpu(Box::new(c))),
    );
    d
}

/// Traces `rays` through `trace_stream` from an iterator, checking that the
/// hits come in ray order, each ray once; returns them.
fn streamed(tracer: &mut Tracer<'_>, rays: &[Ray], query: Query) -> (Vec<Hit>, TraceStats, usize) {
    let mut hits = Vec::new();
    let mut calls = 0;
    let stats = tracer
        .trace_stream(&mut RayIter(rays.iter().copied()), query, |offset, h| {
            assert_eq!(offset, hits.len() as u64, "hits out of order");
            hits.extend_from_slice(h);
            calls += 1;
            Ok(())
        })
        .unwrap();
    assert_eq!(hits.len(), rays.len());
    (hits, stats, calls)
}

/// A RAM budget a few MiB above the largest block, far below the file and
/// the rays: many sweeps, every one within the budget, and the hits of an
/// unbounded trace, closest and any hit, on both backends.
#[test]
fn a_tight_budget_streams_many_sweeps_with_unbounded_hits() {
    let f = dragon("tight");
    let file_bytes = f.header().file_len;
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(200_000, lo, hi, 61);
    let budget = 2 * largest(&f) + (3 << 20);
    assert!(budget < file_bytes / 2, "{budget} bytes is not tight for a {file_bytes}-byte file");
    let unbounded = TraceOptions { ram_budget: 1 << 30, ..Default::default() };
    let cpu = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
    let (want, _) = Tracer::new(&f, &cpu, unbounded).unwrap().trace(&rays, Query::Closest).unwrap();
    let (want_any, _) = Tracer::new(&f, &cpu, unbounded).unwrap().trace(&rays, Query::Any).unwrap();
    // The rays alone (32 B, and 16 B of hits) are more than the budget.
    assert!(rays.len() as u64 * 48 > 2 * budget);
    for device in devices(6 << 20) {
        let tight = TraceOptions { ram_budget: budget, ..Default::default() };
        let mut tracer = Tracer::new(&f, &device, tight).unwrap();
        let (hits, s, calls) = streamed(&mut tracer, &rays, Query::Closest);
        let name = device.name();
        assert!(hits == want, "{name}: the tight budget changed the hits");
        assert!(s.sweeps > 2 && calls as u64 == s.sweeps, "{name}: {} sweeps, {calls} calls", s.sweeps);
        assert!(s.peak_ram_bytes <= budget, "{name}: {} bytes held of {budget}", s.peak_ram_bytes);
        assert_eq!(s.rays, rays.len() as u64);
        // Any hit: which hit is found first depends on the beam order, so
        // the occlusion is what must not change.
        let (any, sa, _) = streamed(&mut tracer, &rays, Query::Any);
        assert!(
            any.iter().zip(&want_any).all(|(a, w)| a.is_hit() == w.is_hit()),
            "{name}: the tight budget changed the occlusion"
        );
        assert!(sa.peak_ram_bytes <= budget, "{name}: {} bytes held of {budget}", sa.peak_ram_bytes);
        // The slice form gives the same.
        let (again, _) = tracer.trace(&rays, Query::Closest).unwrap();
        assert!(again == want, "{name}: trace() differs from trace_stream()");
        eprintln!(
            "{name}: {} sweeps at {budget} bytes for {} rays, {} of {file_bytes} bytes read, peak {}",
            s.sweeps, s.rays, s.bytes_read, s.peak_ram_bytes
        );
    }
}

/// Ten times more rays than `batch`, a RAM budget of half the file: one
/// sweep holds them all, so each block is read once (bytes read within
/// 1.25 of the file), where batches of `batch` rays would each read most
/// of the file again. On the GPU with a budget too small for the blocks,
/// each is also uploaded once.
#[test]
fn a_sweep_reads_each_block_about_once() {
    let f = dragon("once");
    let file_bytes = f.header().file_len;
    let blocks = f.header().blocks as u64;
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(100_000, lo, hi, 67);
    let cpu = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
    let (want, _) =
        Tracer::new(&f, &cpu, TraceOptions::default()).unwrap().trace(&rays, Query::Closest).unwrap();
    let options = TraceOptions { ram_budget: file_bytes / 2, batch: 10_000, ..Default::default() };
    for device in devices(6 << 20) {
        let name = device.name();
        let mut tracer = Tracer::new(&f, &device, options).unwrap();
        let (hits, s, _) = streamed(&mut tracer, &rays, Query::Closest);
        assert!(hits == want, "{name}: hits differ");
        assert!(
            s.bytes_read * 4 <= file_bytes * 5,
            "{name}: {} bytes read of a {file_bytes}-byte file ({} sweeps)",
            s.bytes_read,
            s.sweeps
        );
        assert!(s.block_reads <= blocks + blocks / 4, "{name}: {} reads of {blocks} blocks", s.block_reads);
        assert!(s.peak_ram_bytes <= file_bytes / 2, "{name}: {} bytes held", s.peak_ram_bytes);
        if name == "gpu" {
            assert!(s.block_uploads <= blocks + blocks / 4, "{} uploads of {blocks} blocks", s.block_uploads);
            assert!(s.gpu_evictions > 0, "the blocks should not all fit the GPU");
        }
        eprintln!("{name}: {} sweeps, {} of {file_bytes} bytes read", s.sweeps, s.bytes_read);
    }
}

/// A budget that cannot hold the largest block beside a minimal sweep is
/// refused when the tracer is made, naming both sizes; an error from the
/// hit callback or the ray source stops the trace, and the tracer traces
/// on within its budget after it.
#[test]
fn small_budgets_are_refused_and_errors_stop_a_stream() {
    let f = dragon("errors");
    let cpu = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
    let big = largest(&f);
    let e = Tracer::new(&f, &cpu, TraceOptions { ram_budget: big + 10, ..Default::default() }).err().unwrap();
    let msg = e.to_string();
    assert!(
        matches!(e, mlbvh::Error::InvalidOption { .. })
            && msg.contains(&format!("largest block ({big} bytes)"))
            && msg.contains("minimal sweep"),
        "{msg}"
    );
    let (lo, hi) = scene_box(&f);
    let rays = random_rays(50_000, lo, hi, 71);
    let budget = 2 * big + (1 << 20);
    let mut tracer =
        Tracer::new(&f, &cpu, TraceOptions { ram_budget: budget, ..Default::default() }).unwrap();
    let e = tracer
        .trace_stream(&mut RayIter(rays.iter().copied()), Query::Closest, |_, _| {
            Err(mlbvh::Error::InvalidOption { name: "sink", what: "full".into() })
        })
        .unwrap_err();
    assert!(e.to_string().contains("full"), "{e}");
    struct Failing(usize);
    impl RaySource for Failing {
        fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> mlbvh::Result<usize> {
            if self.0 == 0 {
                return Err(mlbvh::Error::InvalidOption { name: "source", what: "gone".into() });
            }
            let n = max.min(self.0).min(1000);
            out.extend((0..n).map(|_| Ray::new(Vec3::ZERO, Vec3::X, 0.0, 1.0)));
            self.0 -= n;
            Ok(n)
        }
    }
    let e = tracer.trace_stream(&mut Failing(20_000), Query::Closest, |_, _| Ok(())).unwrap_err();
    assert!(e.to_string().contains("gone"), "{e}");
    let (hits, s) = tracer.trace(&rays, Query::Closest).unwrap();
    let (want, _) =
        Tracer::new(&f, &cpu, TraceOptions::default()).unwrap().trace(&rays, Query::Closest).unwrap();
    assert!(hits == want);
    assert!(s.peak_ram_bytes <= budget, "{} of {budget}", s.peak_ram_bytes);
    // No rays: no sweep, no call.
    let s = tracer
        .trace_stream(&mut RayIter(std::iter::empty()), Query::Closest, |_, _| panic!("called"))
        .unwrap();
    assert_eq!((s.rays, s.sweeps), (0, 0));
}
