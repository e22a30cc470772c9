//! The generated scenes of `scene::synthetic` beyond the soup: copies of a
//! scan under rigid transforms and the procedural building. Deterministic,
//! exact counts, ids in order, no defective triangle; the building's SAH
//! against obvhs medium and closest hits against obvhs.

mod common;

use glam::Vec3;
use mlbvh::TriangleSource;
use mlbvh::builder::top::TopMethod;
use mlbvh::scene::synthetic::{Architecture, Copies, Soup};
use mlbvh::scene::{CHUNK_TRIANGLES, MAX_TRIANGLE_IDS};

/// Every triangle of `s` with its id, checking chunk sizes and id order.
fn all(s: &dyn TriangleSource) -> Vec<(u32, mlbvh::Triangle)> {
    let mut v: Vec<(u32, mlbvh::Triangle)> = Vec::new();
    s.for_each_chunk(&mut |c| {
        assert!(c.triangles.len() <= CHUNK_TRIANGLES && !c.triangles.is_empty());
        assert_eq!(c.triangles.len(), c.ids.len());
        v.extend(c.ids.iter().copied().zip(c.triangles.iter().copied()));
        Ok(())
    })
    .unwrap();
    assert!(v.windows(2).all(|w| w[0].0 < w[1].0), "ids not strictly ascending");
    assert_eq!(v.len() as u64, s.len());
    v
}

fn area(t: &mlbvh::Triangle) -> f64 {
    let (a, b, c) = (t.vertex(0).as_dvec3(), t.vertex(1).as_dvec3(), t.vertex(2).as_dvec3());
    (b - a).cross(c - a).length() * 0.5
}

#[test]
fn architecture_is_exact_deterministic_and_sound() {
    for (n, seed) in [(1u64, 1u64), (100, 1), (5_000, 2), (123_457, 3), (1_000_000, 1)] {
        let a = Architecture::new(n, seed);
        assert_eq!(a.len(), n);
        assert_eq!(a.input_triangles(), n);
        let tris = all(&a);
        assert!(tris.iter().enumerate().all(|(i, (id, _))| *id as usize == i), "ids 0..{n}");
        assert!(tris.iter().all(|(_, t)| t.defect().is_none()), "{n}: a defective triangle");
        // Deterministic: the same seed, the same triangles; another seed, others.
        let again = all(&Architecture::new(n, seed));
        assert!(again == tris, "{n}: not deterministic");
        if n >= 5_000 {
            assert!(all(&Architecture::new(n, seed + 1)) != tris, "{n}: the seed changes nothing");
        }
        if n == 1_000_000 {
            // The mix the scene is for: large, long thin and small triangles.
            let (floors, x, z) = a.rooms();
            assert!(floors >= 3 && x >= 5 && z >= 5, "{floors} x {x} x {z}");
            let areas: Vec<f64> = tris.iter().map(|(_, t)| area(t)).collect();
            let big = areas.iter().filter(|&&a| a > 10.0).count();
            let small = areas.iter().filter(|&&a| a < 1e-3).count();
            let long = tris
                .iter()
                .filter(|(_, t)| {
                    let e = [t.vertex(1) - t.vertex(0), t.vertex(2) - t.vertex(1), t.vertex(0) - t.vertex(2)];
                    let l = e.iter().map(|e| e.length()).fold(0.0f32, f32::max);
                    // Longer than a room and at least 20 times longer than wide.
                    l > 6.0 && (l * l) as f64 / (2.0 * area(t)) > 20.0
                })
                .count();
            eprintln!(
                "{floors} x {x} x {z} rooms: {big} triangles over 10 m2, {small} under 1e-3 m2, {long} long thin"
            );
            assert!(big >= 1000 && long >= 100 && small >= n as usize / 4, "{big} {long} {small}");
        }
    }
}

#[test]
fn copies_are_rigid_numbered_by_copy_and_bounded_by_ids() {
    let base = Soup::new(3000, 5);
    let b = all(&base);
    let c = Copies::new(&base, 7, 9).unwrap();
    assert_eq!((c.copies(), c.base_len(), c.input_triangles()), (7, 3000, 21_000));
    assert_eq!(c.len() + c.dropped().total(), 21_000);
    let tris = all(&c);
    assert!(tris.iter().all(|(_, t)| t.defect().is_none()));
    assert!(all(&Copies::new(&base, 7, 9).unwrap()) == tris, "not deterministic");
    assert!(all(&Copies::new(&base, 7, 10).unwrap()) != tris, "the seed changes nothing");
    let mut centres = Vec::new();
    for (id, t) in &tris {
        let (k, i) = (*id as usize / 3000, *id as usize % 3000);
        let o = b[i].1;
        // A rigid transform keeps every edge's length (to f32 rounding).
        for (p, q) in [(0, 1), (1, 2), (2, 0)] {
            let (l0, l1) = ((o.vertex(p) - o.vertex(q)).length(), (t.vertex(p) - t.vertex(q)).length());
            assert!((l0 - l1).abs() <= 4e-6 + 1e-5 * l0, "copy {k} triangle {i}: {l0} vs {l1}");
        }
        if i == 0 {
            centres.push(t.vertex(0));
        }
    }
    // Copies lie apart: no two first triangles of copies coincide.
    assert_eq!(centres.len(), 7);
    for (i, a) in centres.iter().enumerate() {
        assert!(centres[i + 1..].iter().all(|b| (*a - *b).length() > 1e-3));
    }
    // 32-bit ids: refused before anything is read.
    let big = Soup::new(1 << 31, 1);
    assert!(
        matches!(Copies::new(&big, 2, 1), Err(mlbvh::Error::TooManyTriangles { max }) if max == MAX_TRIANGLE_IDS)
    );
    assert!(Copies::new(&base, 0, 1).is_err());
    // The dragon scan: 5 copies, about a million triangles.
    let dragon = mlbvh::Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let d = Copies::new(&dragon, 5, 1).unwrap();
    assert_eq!(d.input_triangles(), 5 * 202_520);
    let (lo, hi) = all(&d)
        .iter()
        .flat_map(|(_, t)| (0..3).map(|k| t.vertex(k)))
        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    eprintln!("5 dragons: {} triangles, {} dropped, box {lo} {hi}", d.len(), d.dropped().total());
}

fn cli() -> std::process::Command {
    // cargo test builds the examples next to the test binaries' folder.
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let path = dir.join("examples").join(format!("mlbvh{}", std::env::consts::EXE_SUFFIX));
    assert!(path.exists(), "example binary not built at {}", path.display());
    std::process::Command::new(path)
}

/// The CLI's `blocks --json` of `scene` on the CPU backend.
fn blocks_json(scene: &str) -> Result<serde_json::Value, String> {
    let out =
        cli().args(["blocks", scene, "--backend", "cpu", "--gpu-budget", "4MiB", "--json"]).output().unwrap();
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    let stdout = String::from_utf8(out.stdout).unwrap();
    Ok(serde_json::from_str(stdout.lines().last().unwrap()).unwrap())
}

#[test]
fn cli_names_architecture_and_copies() {
    let a = blocks_json("architecture:30_000:4").unwrap();
    assert_eq!(a["triangles"], 30_000);
    assert_eq!(blocks_json("architecture:30000:4").unwrap()["digest"], a["digest"]);
    assert_ne!(blocks_json("architecture:30000").unwrap()["digest"], a["digest"]);
    let base = common::data("good/dragon_vrip_res4.ply.gz");
    let spec = |k: &str| format!("copies:{k}:{}", base.display());
    let c = blocks_json(&spec("3:9")).unwrap();
    assert_eq!(c["triangles"], 3 * 11_102);
    assert_eq!(blocks_json(&spec("3:9")).unwrap()["digest"], c["digest"]);
    // No seed field: seed 1.
    assert_eq!(blocks_json(&spec("3")).unwrap()["digest"], blocks_json(&spec("3:1")).unwrap()["digest"]);
    for bad in
        ["architecture:", "architecture:x", "architecture:1:2:3", "architecture:4294967296", "copies:3"]
    {
        let e = blocks_json(bad).expect_err(bad);
        assert!(e.contains(bad), "{bad}: {e}");
    }
    for (k, what) in [("0", "number of copies"), ("x", "number of copies"), ("400000", "32-bit")] {
        let e = blocks_json(&spec(k)).expect_err(k);
        assert!(e.contains(what), "{k}: {e}");
    }
    // The copies' file is an input: an output may not replace it.
    let dir = std::env::temp_dir().join(format!("mlbvh-arch-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let scene = dir.join("base.ply.gz");
    std::fs::copy(&base, &scene).unwrap();
    let out = cli()
        .args([
            "build",
            &format!("copies:2:{}", scene.display()),
            "-o",
            scene.to_str().unwrap(),
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains("names the input"), "{e}");
    assert_eq!(std::fs::read(&scene).unwrap(), std::fs::read(&base).unwrap());
    std::fs::remove_dir_all(dir).ok();
}

/// The building built at `budget` on the CPU with `top`: the report and
/// the opened file.
fn build(
    scene: &Architecture,
    budget: u64,
    top: TopMethod,
) -> (mlbvh::builder::file::BuildReport, mlbvh::format::MlbvhFile) {
    use mlbvh::builder::file::{BuildOptions, build_file};
    let out =
        std::env::temp_dir().join(format!("mlbvh-arch-sah-{}-{budget}-{top:?}.mlbvh", std::process::id()));
    let options = BuildOptions { top, ..Default::default() };
    let r = build_file(&mlbvh::Device::cpu(budget), scene, &options, &out, &mlbvh::NoProgress).unwrap();
    let f = mlbvh::format::MlbvhFile::open(&out).unwrap();
    std::fs::remove_file(out).ok();
    (r, f)
}

/// The quality goal on architecture: SAH against obvhs medium at a
/// small (4 MiB, ~200 blocks) and a large (64 MiB, ~12 blocks) budget. SAH
/// is deterministic, so the bounds are the measured ratios (README, "Top
/// level") with a margin, not timings. Tracing through the file agrees
/// with obvhs.
#[test]
fn architecture_sah_against_obvhs_medium_and_hits_agree() {
    let scene = Architecture::new(1_000_000, 1);
    let reference = common::obvhs::Reference::medium_bvh2(&scene);
    let medium = common::obvhs::sah(&reference.bvh);
    // (budget, bound on the SAH top level's ratio): the goal, 0.9; measured
    // 0.8612 and 0.8676 since spatial splits may keep every reference on
    // one side and a small block may hold 256 duplicates (builder::sbvh,
    // bvh::max_refs), 0.9403 and 0.9383 before (README, "Top level").
    for (budget, bound) in [(4u64 << 20, 0.9), (64 << 20, 0.9)] {
        let (sah, f) = build(&scene, budget, TopMethod::Sah);
        let (lbvh, _) = build(&scene, budget, TopMethod::Lbvh);
        assert_eq!(sah.blocks, lbvh.blocks);
        let (rs, rl) = (sah.sah / medium, lbvh.sah / medium);
        eprintln!(
            "architecture 1M at {} MiB: {} blocks, SAH {rs:.4}x obvhs medium with the SAH top level, \
             {rl:.4}x with the LBVH",
            budget >> 20,
            sah.blocks
        );
        assert!(rs < bound, "SAH {rs} x obvhs medium, bound {bound}");
        assert!(sah.sah <= lbvh.sah, "the SAH top level is worse than the LBVH: {rs} vs {rl}");
        // With Morton blocks, the plaza's and roof's fans, and only they,
        // are large (key bit 63), in a block of their own.
        let morton =
            mlbvh::builder::BlockOptions { cut: mlbvh::builder::cut::Cut::Morton, ..Default::default() };
        let blocked = mlbvh::builder::block_scene(&mlbvh::Device::cpu(budget), &scene, &morton).unwrap();
        let large = blocked.blocking.large;
        assert!((100..1000).contains(&large), "{large} large triangles");
        let last = blocked.blocks().last().unwrap();
        assert_eq!(last.start + last.len, 1_000_000);
        assert!(last.len <= large);
        if budget == 4 << 20 {
            f.verify().unwrap();
            let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
            // Rays from outside, and from a room's height inside the building.
            let mut rays = mlbvh::trace::random_rays(100_000, lo, hi, 3);
            rays.extend(common::camera_rays(200, 200, lo, hi));
            let inside = Vec3::new(hi.x * 0.4, 1.6, hi.z * 0.45);
            rays.extend(mlbvh::trace::pinhole_rays(
                200,
                200,
                inside,
                inside + Vec3::new(1.0, -0.1, 0.3),
                90.0,
            ));
            let theirs = reference.closest_all(&rays);
            let device = mlbvh::Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
            let (hits, stats) = mlbvh::trace::Tracer::new(&f, &device, Default::default())
                .unwrap()
                .trace(&rays, mlbvh::trace::Query::Closest)
                .unwrap();
            let a = mlbvh::trace::agreement(&hits, &theirs);
            eprintln!("{} rays, {} hits, agreement with obvhs {a:.6}", stats.rays, stats.hits);
            assert!(a >= 0.9999, "agreement {a}");
            assert!(stats.hits > 50_000, "{} hits", stats.hits);
        }
    }
}
