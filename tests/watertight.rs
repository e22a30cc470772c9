//! From inside a closed, manifold mesh every ray hits (pbrt-v4's
//! `Triangle.Watertight`, done through the whole tracer rather than one
//! triangle): a jittered tessellated sphere and a cube whose faces are
//! grids, rays aimed exactly at their vertices and edge midpoints, rays
//! lying in the axis-aligned planes that hold node boundaries, and random
//! rays; at several scales and offsets, in one block and in many, built on
//! the CPU and on the GPU, traced on the CPU and on the GPU (bit-identical).
//! Closest hits are checked against a brute force over every triangle,
//! and every escape against every triangle with
//! `trace::ray_triangle`, so a failure says whether the intersection or
//! the traversal let the ray through.

mod common;

use common::XorShift as Rng;
use glam::Vec3;
use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::format::MlbvhFile;
use mlbvh::trace::{Hit, Query, Ray, TraceOptions, Tracer, ray_triangle};
use mlbvh::{Device, NoProgress};
use mlbvh::{GpuOptions, SceneBuilder};

/// A closed mesh: its triangles, and the points rays are aimed at.
struct Mesh {
    tris: Vec<[Vec3; 3]>,
    /// Every vertex, once.
    verts: Vec<Vec3>,
    /// Every edge's endpoints, once.
    edges: Vec<(Vec3, Vec3)>,
}

impl Mesh {
    /// Builds the mesh from indexed triangles, collecting unique vertices and edges.
    fn indexed(points: Vec<Vec3>, faces: Vec<[usize; 3]>) -> Mesh {
        let mut edges = std::collections::BTreeSet::new();
        for f in &faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                edges.insert((a.min(b), a.max(b)));
            }
        }
        Mesh {
            tris: faces.iter().map(|f| [points[f[0]], points[f[1]], points[f[2]]]).collect(),
            edges: edges.into_iter().map(|(a, b)| (points[a], points[b])).collect(),
            verts: points,
        }
    }

    fn transformed(&self, scale: f32, offset: Vec3) -> Mesh {
        let t = |p: Vec3| p * scale + offset;
        Mesh {
            tris: self.tris.iter().map(|v| v.map(t)).collect(),
            verts: self.verts.iter().map(|&p| t(p)).collect(),
            edges: self.edges.iter().map(|&(a, b)| (t(a), t(b))).collect(),
        }
    }
}

/// A direction uniform on the sphere.
fn random_dir(rng: &mut Rng) -> Vec3 {
    let z = 2.0 * rng.f() - 1.0;
    let phi = std::f32::consts::TAU * rng.f();
    let s = (1.0 - z * z).max(0.0).sqrt();
    Vec3::new(s * phi.cos(), s * phi.sin(), z)
}

/// A UV sphere of `rings` × `segments` with every vertex pushed out along
/// its radius by a random amount (radius 1 to 1.3): closed, shared
/// vertices bit-identical, no two triangles coplanar by accident.
fn jittered_sphere(rings: usize, segments: usize, seed: u64) -> Mesh {
    let mut rng = Rng(seed | 1);
    let mut p = vec![Vec3::Z, Vec3::NEG_Z];
    for i in 1..rings {
        let theta = std::f32::consts::PI * i as f32 / rings as f32;
        for j in 0..segments {
            let phi = std::f32::consts::TAU * j as f32 / segments as f32;
            let r = 1.0 + 0.3 * rng.f();
            p.push(r * Vec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()));
        }
    }
    let at = |i: usize, j: usize| 2 + (i - 1) * segments + j % segments;
    let mut f = Vec::new();
    for j in 0..segments {
        f.push([0, at(1, j), at(1, j + 1)]);
        f.push([1, at(rings - 1, j + 1), at(rings - 1, j)]);
    }
    for i in 1..rings - 1 {
        for j in 0..segments {
            f.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            f.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    Mesh::indexed(p, f)
}

/// The cube [-1, 1]³ with every face an `n` × `n` grid of quads, each two
/// triangles: flat, axis-aligned leaves whose boxes meet on grid lines.
fn grid_cube(n: usize) -> Mesh {
    let mut index = std::collections::HashMap::new();
    let mut p = Vec::new();
    let mut id = |q: [i32; 3]| -> usize {
        *index.entry(q).or_insert_with(|| {
            p.push(Vec3::new(q[0] as f32, q[1] as f32, q[2] as f32) * (2.0 / n as f32) - Vec3::ONE);
            p.len() - 1
        })
    };
    let n = n as i32;
    let mut f = Vec::new();
    for axis in 0..3 {
        for side in [0, n] {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            for i in 0..n {
                for j in 0..n {
                    let q = |di: i32, dj: i32| {
                        let mut c = [0; 3];
                        c[axis] = side;
                        c[u] = i + di;
                        c[v] = j + dj;
                        c
                    };
                    let (a, b, c, d) = (id(q(0, 0)), id(q(1, 0)), id(q(1, 1)), id(q(0, 1)));
                    f.push([a, b, c]);
                    f.push([a, c, d]);
                }
            }
        }
    }
    Mesh::indexed(p, f)
}

/// Two closed meshes, one inside the other: a cube of 12 big triangles
/// (2 a face) around a fine jittered sphere. The big triangles overlap
/// everything, so the SBVH clips them with spatial splits; a ray from
/// between the two must hit one or the other.
fn cube_around_sphere() -> Mesh {
    let big = grid_cube(1).transformed(3.0, Vec3::ZERO);
    let small = jittered_sphere(40, 40, 3);
    let mut m = big;
    m.tris.extend(small.tris);
    m.verts.extend(small.verts);
    m.edges.extend(small.edges);
    m
}

/// Rays from inside `mesh`: origins at `centre` and at random points
/// within `inner` of it; aimed at every vertex and edge midpoint; lying in
/// axis-aligned planes through vertices (where node boxes meet), aimed at
/// the vertices on them and at random points; and random directions.
fn inside_rays(mesh: &Mesh, centre: Vec3, inner: f32, seed: u64) -> Vec<Ray> {
    let mut rng = Rng(seed | 1);
    let point = |rng: &mut Rng| {
        centre + inner * Vec3::new(2.0 * rng.f() - 1.0, 2.0 * rng.f() - 1.0, 2.0 * rng.f() - 1.0)
    };
    let mut origins = vec![centre];
    for _ in 0..7 {
        origins.push(point(&mut rng));
    }
    let ray = |o: Vec3, target: Vec3| Ray::new(o, target - o, 0.0, f32::INFINITY);
    let mut rays = Vec::new();
    for &o in &origins {
        rays.extend(mesh.verts.iter().map(|&v| ray(o, v)));
        rays.extend(mesh.edges.iter().map(|&(a, b)| ray(o, (a + b) * 0.5)));
        rays.extend((0..500).map(|_| Ray::new(o, random_dir(&mut rng), 0.0, f32::INFINITY)));
    }
    // In a plane `axis = c` through vertices: the origin and the target
    // share that coordinate exactly, so the direction's component is 0.
    for axis in 0..3 {
        let mut planes: Vec<u32> = mesh
            .verts
            .iter()
            .filter(|v| (v[axis] - centre[axis]).abs() < inner)
            .map(|v| v[axis].to_bits())
            .collect();
        planes.sort_unstable();
        planes.dedup();
        let step = planes.len().div_ceil(8).max(1);
        for c in planes.iter().step_by(step).map(|&b| f32::from_bits(b)) {
            for _ in 0..3 {
                let mut o = point(&mut rng);
                o[axis] = c;
                for &v in mesh.verts.iter().filter(|v| v[axis] == c) {
                    rays.push(ray(o, v));
                }
                for _ in 0..100 {
                    let mut d = random_dir(&mut rng);
                    d[axis] = 0.0;
                    rays.push(Ray::new(o, d, 0.0, f32::INFINITY));
                }
            }
        }
    }
    rays
}

/// The closest hit over every triangle (ids are mesh positions).
fn brute_force(mesh: &Mesh, r: &Ray) -> Hit {
    let mut best = Hit::MISS;
    for (id, t) in mesh.tris.iter().enumerate() {
        if let Some(th) = ray_triangle(r, *t)
            && th.t < best.t
        {
            best = Hit { t: th.t, tri: id as u32, u: th.u, v: th.v };
        }
    }
    best
}

fn device(budget: u64) -> Option<Device> {
    common::gpu_with(GpuOptions { budget_bytes: budget, ..Default::default() })
        .map(|c| Device::Gpu(Box::new(c)))
}

fn scene_of(mesh: &Mesh) -> mlbvh::Scene {
    let mut b = SceneBuilder::new();
    for t in &mesh.tris {
        b.push(t[0], t[1], t[2]).unwrap();
    }
    b.finish().unwrap()
}

fn build(mesh: &Mesh, name: &str, on: &Device) -> MlbvhFile {
    let scene = scene_of(mesh);
    let out = std::env::temp_dir().join(format!(
        "mlbvh-watertight-{}-{name}-{}.mlbvh",
        std::process::id(),
        on.name()
    ));
    build_file(on, &scene, &BuildOptions::default(), &out, &NoProgress).unwrap();
    let f = MlbvhFile::open(&out).unwrap();
    std::fs::remove_file(&out).ok();
    f
}

/// Traces `rays` through `mesh` built on each device and traced on each;
/// asserts every ray hits and the backends agree bit for bit.
fn check(mesh: &Mesh, rays: &[Ray], name: &str, budget: u64) {
    let gpu = device(64 << 20);
    let mut builders = vec![Device::cpu(budget)];
    builders.extend(device(budget));
    for on in &builders {
        let f = build(mesh, name, on);
        let (cpu, stats) =
            Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
                .unwrap()
                .trace(rays, Query::Closest)
                .unwrap();
        let escaped: Vec<usize> = (0..rays.len()).filter(|&i| !cpu[i].is_hit()).collect();
        // Whether the intersection alone would have caught each escape.
        let caught = escaped
            .iter()
            .filter(|&&i| mesh.tris.iter().any(|t| ray_triangle(&rays[i], *t).is_some()))
            .count();
        // The outside yardstick, for the record: obvhs on the same rays.
        let theirs = if on.name() == "cpu" {
            common::obvhs_hits(&scene_of(mesh), rays).iter().filter(|h| !h.is_hit()).count()
        } else {
            0
        };
        eprintln!(
            "{name} (built on {}): {} triangles, {} references, {} blocks, {} rays, {} escaped on the CPU ({caught} of them hit by ray_triangle on some triangle; obvhs: {theirs} escaped)",
            on.name(),
            mesh.tris.len(),
            f.header().references,
            f.header().blocks,
            rays.len(),
            escaped.len()
        );
        assert!(
            escaped.is_empty(),
            "{name}: {} of {} rays escaped, e.g. {:?}",
            escaped.len(),
            rays.len(),
            &rays[escaped[0]]
        );
        assert_eq!(stats.invalid_rays, 0);
        // The traversal drops no nearer hit either: the closest hit is the
        // brute force's, the nearest t and on equal t the smaller id.
        if mesh.tris.len() * rays.len() <= 50_000_000 {
            let wrong = (0..rays.len()).filter(|&i| cpu[i] != brute_force(mesh, &rays[i])).count();
            assert_eq!(wrong, 0, "{name}: {wrong} closest hits differ from the brute force's");
        }
        let (any, _) = Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), TraceOptions::default())
            .unwrap()
            .trace(rays, Query::Any)
            .unwrap();
        assert!(any.iter().all(Hit::is_hit), "{name}: an any-hit ray escaped");
        if let Some(g) = &gpu {
            let (hits, _) =
                Tracer::new(&f, g, TraceOptions::default()).unwrap().trace(rays, Query::Closest).unwrap();
            let differ = (0..rays.len()).filter(|&i| hits[i] != cpu[i]).count();
            assert_eq!(differ, 0, "{name}: {differ} GPU hits differ from the CPU's");
            let (gany, _) =
                Tracer::new(&f, g, TraceOptions::default()).unwrap().trace(rays, Query::Any).unwrap();
            assert!(gany.iter().all(Hit::is_hit), "{name}: a GPU any-hit ray escaped");
        }
    }
}

#[test]
fn no_ray_escapes_a_jittered_sphere() {
    let sphere = jittered_sphere(16, 16, 12111);
    assert_eq!(sphere.tris.len(), 480);
    for (scale, offset) in [
        (1.0, Vec3::ZERO),
        (1e-24, Vec3::ZERO),
        (1e-9, Vec3::ZERO),
        (1e9, Vec3::ZERO),
        (1e18, Vec3::ZERO),
        (1.0, Vec3::new(1e3, -2e3, 5e2)),
    ] {
        let m = sphere.transformed(scale, offset);
        let rays = inside_rays(&m, offset, 0.4 * scale, 7);
        check(&m, &rays, &format!("sphere x{scale:e} at {offset}"), 64 << 20);
    }
}

#[test]
fn no_ray_escapes_a_grid_cube() {
    let cube = grid_cube(8);
    assert_eq!(cube.tris.len(), 768);
    for (scale, offset) in [
        (1.0, Vec3::ZERO),
        (1e-24, Vec3::ZERO),
        (1e-9, Vec3::ZERO),
        (1e9, Vec3::ZERO),
        (1e18, Vec3::ZERO),
        (1.0, Vec3::new(1e3, -2e3, 5e2)),
    ] {
        let m = cube.transformed(scale, offset);
        let rays = inside_rays(&m, offset, 0.6 * scale, 9);
        check(&m, &rays, &format!("cube x{scale:e} at {offset}"), 64 << 20);
    }
}

/// Every point where an edge of a triangle crosses the plane of one of its
/// leaf boxes' faces lies (exactly, in f64) inside one of those leaf boxes:
/// the clipped boxes of spatial splits cover the triangle where it is cut,
/// which is where rounding could make them fall short. Returns the number
/// of duplicated triangles checked.
fn check_clipped_boxes(f: &MlbvhFile) -> usize {
    let mut checked = 0;
    for b in 0..f.header().blocks {
        let block = f.read_block(b).unwrap();
        // Every leaf box (min, max) each triangle id is referenced from.
        let mut boxes: std::collections::HashMap<u32, Vec<[[f64; 3]; 2]>> = Default::default();
        for n in block.nodes.iter().filter(|n| n.count > 0) {
            for t in &block.tris[n.first as usize..(n.first + n.count) as usize] {
                boxes.entry(t.id).or_default().push([n.min.map(f64::from), n.max.map(f64::from)]);
            }
        }
        let mut done = std::collections::HashSet::new();
        for t in &block.tris {
            let leaves = &boxes[&t.id];
            if leaves.len() < 2 || !done.insert(t.id) {
                continue;
            }
            checked += 1;
            let v = t.vertices().map(|p| p.as_dvec3());
            let inside = |x: glam::DVec3| {
                leaves.iter().any(|[lo, hi]| {
                    (0..3).all(|k| x[k] >= lo[k] - 1e-12 * lo[k].abs() && x[k] <= hi[k] + 1e-12 * hi[k].abs())
                })
            };
            for [lo, hi] in leaves {
                for (k, c) in (0..3).flat_map(|k| [(k, lo[k]), (k, hi[k])]) {
                    for e in 0..3 {
                        let (p, q) = (v[e], v[(e + 1) % 3]);
                        if (p[k] - c) * (q[k] - c) < 0.0 {
                            let x = p + (q - p) * ((c - p[k]) / (q[k] - p[k]));
                            assert!(
                                inside(x),
                                "block {b}: triangle {} crosses its leaf plane {k} = {c} at {x}, outside all {} of its leaf boxes",
                                t.id,
                                leaves.len()
                            );
                        }
                    }
                }
            }
        }
    }
    checked
}

#[test]
fn clipped_reference_boxes_cover_their_triangles() {
    let mut built = vec![Device::cpu(64 << 20)];
    built.extend(device(64 << 20));
    for on in &built {
        let f = build(&cube_around_sphere(), "clip", on);
        let n = check_clipped_boxes(&f);
        let dragon = mlbvh::Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap();
        let out = std::env::temp_dir().join(format!(
            "mlbvh-watertight-{}-dragon-{}.mlbvh",
            std::process::id(),
            on.name()
        ));
        build_file(on, &dragon, &BuildOptions::default(), &out, &NoProgress).unwrap();
        let d = MlbvhFile::open(&out).unwrap();
        std::fs::remove_file(&out).ok();
        let m = check_clipped_boxes(&d);
        eprintln!("built on {}: {n} + {m} triangles with clipped references checked", on.name());
        assert!(n >= 8 && m >= 100, "too few spatial splits to test: {n}, {m}");
    }
}

#[test]
fn no_ray_escapes_clipped_references() {
    let m = cube_around_sphere();
    // Origins between the sphere (radius 1 to 1.3) and the cube (half size 3).
    for (scale, offset) in [(1.0, Vec3::ZERO), (1e5, Vec3::new(3e5, 0.0, -1e5))] {
        let m = m.transformed(scale, offset);
        let rays = inside_rays(&m, offset + Vec3::new(2.0, 2.0, 2.0) * scale, 0.6 * scale, 17);
        check(&m, &rays, &format!("cube around a sphere x{scale:e} at {offset}"), 64 << 20);
    }
}

#[test]
fn no_ray_escapes_closed_meshes_cut_into_many_blocks() {
    // Big enough for several 4 MiB blocks: rays cross block boundaries,
    // records meet at equal entry distances.
    let cube = grid_cube(40);
    let rays = inside_rays(&cube, Vec3::ZERO, 0.6, 11);
    check(&cube, &rays, "cube 40x40", 4 << 20);
    let sphere = jittered_sphere(100, 96, 5);
    let rays = inside_rays(&sphere, Vec3::ZERO, 0.4, 13);
    check(&sphere, &rays, "sphere 100x96", 4 << 20);
}
