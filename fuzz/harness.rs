//! What each fuzz target does with one input, shared by the cargo-fuzz
//! targets (`fuzz/fuzz_targets/`) and the regression test that replays
//! every input they ever crashed on (`tests/fuzz_regressions.rs`). Each
//! function returns normally for any input, error or not; a panic, an
//! abort, a hang or a blown memory limit is a finding.
#![allow(dead_code)]

// The tests' file surgery: `rechecksum` recomputes every checksum.
#[path = "../tests/common/parts.rs"]
mod parts;

use glam::Vec3;
use mlbvh::format::MlbvhFile;
use mlbvh::trace::{Hit, Query, Ray, TraceOptions, Tracer, TriHit, ray_triangle};
use mlbvh::{Device, NoProgress};
use mlbvh::{Error, Scene, TriangleSource};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A folder of this process's own for the files an input is written to
/// (the loaders and the reader take paths).
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        // Integration tests have a target-owned temp folder; the fuzzer
        // runs fastest on a RAM disk.
        let base = match option_env!("CARGO_TARGET_TMPDIR") {
            Some(t) => PathBuf::from(t),
            None if Path::new("/dev/shm").is_dir() => PathBuf::from("/dev/shm"),
            None => std::env::temp_dir(),
        };
        let d = base.join(format!("mlbvh-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(d.join("scene")).expect("scratch folder");
        // A buffer beside the scene, so glTF inputs can name a real file.
        std::fs::write(d.join("scene/buf.bin"), box_buffer(unit_corner)).expect("scratch buffer");
        // And one outside its folder, which a glTF must never reach: the
        // same layout, with corners no other input has (check_contained).
        std::fs::write(d.join("outside.bin"), box_buffer(outside_corner)).expect("scratch buffer");
        d
    })
}

/// Coordinate `k` of corner `i` of the unit box (`buf.bin`).
fn unit_corner(i: u32, k: u32) -> f32 {
    ((i >> k) & 1) as f32
}

/// Coordinate `k` of corner `i` of `outside.bin`'s box: 777 plus a half
/// for the corner's bit, plus an eighth per axis, so that no coordinate is
/// another's and none is a unit box's.
fn outside_corner(i: u32, k: u32) -> f32 {
    777.0 + 0.5 * unit_corner(i, k) + 0.125 * k as f32
}

/// 8 corners of a box (coordinate `k` of corner `i` is `corner(i, k)`) as
/// f32 VEC3, then 36 u16 indices: 168 bytes.
fn box_buffer(corner: fn(u32, u32) -> f32) -> Vec<u8> {
    let mut b = Vec::new();
    for i in 0..8u32 {
        for k in 0..3 {
            b.extend_from_slice(&corner(i, k).to_le_bytes());
        }
    }
    let faces: [u16; 36] = [
        0, 1, 3, 0, 3, 2, 4, 6, 7, 4, 7, 5, 0, 4, 5, 0, 5, 1, 2, 3, 7, 2, 7, 6, 0, 2, 6, 0, 6, 4, 1, 5, 7, 1,
        7, 3,
    ];
    for f in faces {
        b.extend_from_slice(&f.to_le_bytes());
    }
    b
}

/// An error must be one line that names something.
fn check_error(e: &Error) {
    let m = e.to_string();
    assert!(!m.is_empty() && !m.contains('\n'), "error is not one line: {m:?}");
}

/// Writes `bytes` as `scene/<name>` and loads it as a scene.
pub fn load_scene(bytes: &[u8], name: &str) {
    let path = scratch().join("scene").join(name);
    std::fs::write(&path, bytes).expect("write input");
    match Scene::load(&path) {
        Ok(scene) => {
            check_scene(&scene);
            check_contained(&scene, &path);
        }
        Err(e) => check_error(&e),
    }
}

/// A loaded scene read nothing outside the scratch `scene/` folder: every
/// file it names (the scene file first) lies inside it once symlinks and
/// `..` are resolved, and no kept triangle has a vertex at a corner of
/// `outside.bin` (as it would, read through an untransformed node).
fn check_contained(scene: &Scene, path: &Path) {
    let folder = scratch().join("scene").canonicalize().expect("scratch folder");
    assert_eq!(
        scene.files().first().map(|f| f.as_path()),
        Some(path),
        "files() does not start with the scene file"
    );
    for f in scene.files() {
        let real = f
            .canonicalize()
            .unwrap_or_else(|e| panic!("the load read {}, which cannot be resolved: {e}", f.display()));
        assert!(real.starts_with(&folder), "the load read {}, outside {}", real.display(), folder.display());
    }
    let corners: Vec<[f32; 3]> = (0..8).map(|i| [0, 1, 2].map(|k| outside_corner(i, k))).collect();
    scene
        .for_each_chunk(&mut |c| {
            for (t, id) in c.triangles.iter().zip(c.ids) {
                assert!(
                    !t.v.iter().any(|v| corners.contains(v)),
                    "triangle {id} {t:?} has a vertex of outside.bin"
                );
            }
            Ok(())
        })
        .expect("in-memory chunks");
}

/// A loaded scene keeps only finite triangles with ascending ids below its
/// input count.
fn check_scene(scene: &Scene) {
    let mut last: Option<u32> = None;
    let mut kept = 0u64;
    scene
        .for_each_chunk(&mut |c| {
            assert_eq!(c.triangles.len(), c.ids.len());
            for (t, &id) in c.triangles.iter().zip(c.ids) {
                assert!(t.v.iter().flatten().all(|x| x.is_finite()), "a kept triangle is not finite");
                assert!(last.is_none_or(|l| id > l), "ids not ascending");
                assert!((id as u64) < scene.input_triangles(), "id {id} past the input count");
                last = Some(id);
                kept += 1;
            }
            Ok(())
        })
        .expect("in-memory chunks");
    assert_eq!(kept, scene.len_kept());
}

/// `bytes` as a gzip stream: `bytes[0]` picks the format (even: OBJ, odd:
/// PLY) and whether the rest is compressed here first (bit 1: a valid
/// stream of the rest) or is taken as the stream itself.
pub fn load_gzip(bytes: &[u8]) {
    let Some((&mode, rest)) = bytes.split_first() else { return };
    let name = if mode & 1 == 0 { "input.obj.gz" } else { "input.ply.gz" };
    if mode & 2 != 0 {
        use std::io::Write;
        let mut z = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        z.write_all(rest).expect("in memory");
        load_scene(&z.finish().expect("in memory"), name);
    } else {
        load_scene(rest, name);
    }
}

/// Rays through a file: a few spread over its scene box.
fn probe_rays(f: &MlbvhFile) -> Vec<Ray> {
    let h = f.header();
    let (lo, hi) = (Vec3::from_array(h.scene_min), Vec3::from_array(h.scene_max));
    let (lo, hi) = if lo.is_finite() && hi.is_finite() && lo.cmple(hi).all() {
        (lo, hi)
    } else {
        (Vec3::splat(-1.0), Vec3::ONE)
    };
    mlbvh::trace::random_rays(64, lo, hi, 1)
}

/// Takes `bytes[1..]` as a `.mlbvh` (its checksums recomputed first when
/// `bytes[0]` is odd), opens it, reads and verifies every block and traces
/// rays through it on the CPU: errors are fine, hits must be sound.
pub fn mlbvh_file(bytes: &[u8]) {
    let Some((&mode, rest)) = bytes.split_first() else { return };
    let mut bytes = rest.to_vec();
    if mode & 1 != 0 {
        // A hostile file passes its checksums: only the structural checks
        // stand between its bytes and the tracer.
        parts::rechecksum(&mut bytes);
    }
    // In memory: the same checks as a file (MlbvhFile::from_bytes), and
    // no file system in the loop.
    let f = match MlbvhFile::from_bytes("input.mlbvh", bytes) {
        Ok(f) => f,
        Err(e) => return check_error(&e),
    };
    if let Err(e) = f.check_complete() {
        check_error(&e);
    }
    for i in 0..f.blocks().len() as u32 {
        if let Err(e) = f.read_block(i) {
            check_error(&e);
        }
    }
    if let Err(e) = f.verify() {
        check_error(&e);
    }
    let options = TraceOptions { ram_budget: 64 << 20, batch: 16, ..Default::default() };
    let rays = probe_rays(&f);
    let cpu = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
    let tracer = Tracer::new(&f, &cpu, options);
    let mut tracer = match tracer {
        Ok(t) => t,
        Err(e) => return check_error(&e),
    };
    for q in [Query::Closest, Query::Any] {
        match tracer.trace(&rays, q) {
            Ok((hits, _)) => {
                assert_eq!(hits.len(), rays.len());
                for (h, r) in hits.iter().zip(&rays) {
                    check_hit(h, r, f.header().input_triangles);
                }
            }
            Err(e) => check_error(&e),
        }
    }
}

/// A hit is a miss, or a finite t within the ray's range on a triangle id
/// the file has.
fn check_hit(h: &Hit, r: &Ray, input_triangles: u64) {
    if !h.is_hit() {
        assert_eq!(*h, Hit::MISS, "a miss that is not Hit::MISS");
        return;
    }
    assert!(r.is_valid(), "an invalid ray hit");
    assert!(
        h.t.is_finite() && h.t >= r.tmin && h.t <= r.tmax,
        "hit t {} outside [{}, {}]",
        h.t,
        r.tmin,
        r.tmax
    );
    assert!(h.u.is_finite() && h.v.is_finite(), "hit {h:?}: barycentrics not finite");
    assert!((h.tri as u64) < input_triangles, "hit id {} past {input_triangles}", h.tri);
}

/// The scene the ray target traces: a closed grid box and a triangle soup,
/// built once on the CPU.
struct RayScene {
    file: MlbvhFile,
    tris: Vec<[Vec3; 3]>,
}

fn ray_scene() -> &'static RayScene {
    static S: OnceLock<RayScene> = OnceLock::new();
    S.get_or_init(|| {
        let mut tris = Vec::new();
        // A 4x4-grid cube [-1, 1]^3: flat faces whose leaves meet on grid lines.
        let n = 4;
        let g = |i: i32| -1.0 + 2.0 * i as f32 / n as f32;
        for axis in 0..3 {
            for side in [0, n] {
                for i in 0..n {
                    for j in 0..n {
                        let p = |di: i32, dj: i32| {
                            let mut c = [0.0; 3];
                            c[axis] = g(side);
                            c[(axis + 1) % 3] = g(i + di);
                            c[(axis + 2) % 3] = g(j + dj);
                            Vec3::from_array(c)
                        };
                        tris.push([p(0, 0), p(1, 0), p(1, 1)]);
                        tris.push([p(0, 0), p(1, 1), p(0, 1)]);
                    }
                }
            }
        }
        // And long slivers inside it, for spatial splits.
        for k in 0..64 {
            let a = k as f32 * 0.098;
            tris.push([
                Vec3::new(-0.9, a.sin() * 0.5, a.cos() * 0.5),
                Vec3::new(0.9, a.cos() * 0.5, a.sin() * 0.5),
                Vec3::new(0.0, 0.6, -0.2 + 0.005 * k as f32),
            ]);
        }
        let mut b = mlbvh::SceneBuilder::new();
        for t in &tris {
            b.push(t[0], t[1], t[2]).expect("small scene");
        }
        let scene = b.finish().expect("non-empty");
        let path = scratch().join("rays.mlbvh");
        mlbvh::builder::file::build_file(
            &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES),
            &scene,
            &Default::default(),
            &path,
            &NoProgress,
        )
        .expect("build the ray scene");
        RayScene { file: MlbvhFile::open(&path).expect("open the ray scene"), tris }
    })
}

/// `bytes` as a ray file (a whole number of 32-byte rays; a tail is cut)
/// traced through a fixed scene on the CPU. Every hit is a hit of
/// `ray_triangle` on its triangle with the same `(t, u, v)`; no triangle
/// whose box the ray touches (by the tracer's own conservative slab test)
/// is hit nearer; from inside the closed box every ray hits; any hit
/// agrees on occlusion. (Triangles whose box the ray misses may still be
/// "hit" by the triangle test's rounding where the ray passes within an
/// ulp of their edge: those are not counted against the tracer.)
pub fn rays(bytes: &[u8]) {
    let s = ray_scene();
    let path = scratch().join("input.rays");
    // Mostly cut to whole rays; now and then as it is, for the reader's
    // refusal of a partial ray.
    let whole = if bytes.len() % 64 == 1 { bytes.len() } else { bytes.len() / 32 * 32 };
    std::fs::write(&path, &bytes[..whole]).expect("write input");
    let rays = match mlbvh::trace::read_rays(&path) {
        Ok(r) => r,
        Err(e) => return check_error(&e),
    };
    let cpu = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
    let mut tracer = Tracer::new(&s.file, &cpu, TraceOptions::default()).expect("tracer");
    let (hits, stats) = tracer.trace(&rays, Query::Closest).expect("trace");
    let (any, _) = tracer.trace(&rays, Query::Any).expect("trace");
    assert_eq!(stats.invalid_rays, rays.iter().filter(|r| !r.is_valid()).count() as u64);
    for (r, h) in rays.iter().zip(&hits) {
        check_hit(h, r, s.tris.len() as u64);
        if h.is_hit() {
            assert_eq!(
                ray_triangle(r, s.tris[h.tri as usize]),
                Some(TriHit { t: h.t, u: h.u, v: h.v }),
                "ray {r:?}: hit {h:?} is not its triangle's"
            );
        }
        if !r.is_valid() {
            continue;
        }
        let slabs = mlbvh::trace::RaySlabs::new(r);
        for (id, t) in s.tris.iter().enumerate() {
            let (lo, hi) = (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]));
            if slabs.enter(&lo.to_array(), &hi.to_array(), r.tmax).is_none() {
                continue;
            }
            if let Some(TriHit { t: d, .. }) = ray_triangle(r, *t) {
                assert!(
                    h.is_hit() && h.t <= d,
                    "ray {r:?}: triangle {id} is hit at {d}, the tracer gave {h:?}"
                );
            }
        }
        let inside = r.origin().abs().cmplt(Vec3::splat(0.99)).all();
        if inside && r.tmin == 0.0 && r.tmax == f32::INFINITY {
            assert!(h.is_hit(), "ray {r:?} escaped the closed box");
        }
    }
    for (k, (a, c)) in any.iter().zip(&hits).enumerate() {
        assert_eq!(a.is_hit(), c.is_hit(), "ray {:?}: any hit disagrees on occlusion", rays[k]);
    }
}
