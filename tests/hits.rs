//! Closest hits of a plain CPU traversal of a built `.mlbvh` (top tree,
//! then each entered block's tree) equal obvhs's for 100k random rays.

mod common;

use glam::{Vec3, Vec3A};
use mlbvh::Scene;
use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::bvh::Node;
use mlbvh::format::{BlockData, MlbvhFile};
use mlbvh::trace::RefHit;
use mlbvh::{Device, NoProgress};

fn slab(n: &Node, o: Vec3, inv: Vec3, tmax: f32) -> bool {
    let t0 = (Vec3::from_array(n.min) - o) * inv;
    let t1 = (Vec3::from_array(n.max) - o) * inv;
    let near = t0.min(t1).max_element().max(0.0);
    let far = t0.max(t1).min_element().min(tmax);
    near <= far
}

/// Closest hit through every block the ray's box test enters, each
/// triangle by obvhs's intersection.
fn trace(top: &[Node], blocks: &[BlockData], o: Vec3, d: Vec3) -> RefHit {
    let inv = d.recip();
    let ray = obvhs::ray::Ray::new(Vec3A::from(o), Vec3A::from(d), 0.0, f32::INFINITY);
    let mut best = RefHit::MISS;
    let mut stack = vec![0usize];
    while let Some(i) = stack.pop() {
        let n = &top[i];
        if !slab(n, o, inv, best.t) {
            continue;
        }
        if !n.is_leaf() {
            stack.extend([n.first as usize, n.first as usize + 1]);
            continue;
        }
        let b = &blocks[n.first as usize];
        let mut s = vec![0usize];
        while let Some(k) = s.pop() {
            let m = &b.nodes[k];
            if !slab(m, o, inv, best.t) {
                continue;
            }
            if m.is_leaf() {
                for t in &b.tris[m.first as usize..(m.first + m.count) as usize] {
                    let h = common::obvhs::vertices(t.vertices()).intersect(&ray);
                    if h < best.t || (h == best.t && h < f32::INFINITY && t.id < best.tri) {
                        best = RefHit { t: h, tri: t.id };
                    }
                }
            } else {
                s.extend([m.first as usize, m.first as usize + 1]);
            }
        }
    }
    best
}

#[test]
fn closest_hits_equal_obvhs_for_100k_random_rays() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let out = std::env::temp_dir().join(format!("mlbvh-hits-{}.mlbvh", std::process::id()));
    let options = BuildOptions::default();
    build_file(&Device::cpu(4 << 20), &scene, &options, &out, &NoProgress).unwrap();
    let f = MlbvhFile::open(&out).unwrap();
    let blocks: Vec<BlockData> = (0..f.header().blocks).map(|i| f.read_block(i).unwrap()).collect();
    assert!(blocks.len() >= 8);

    let reference = common::obvhs::Reference::medium_bvh2(&scene);

    let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
    let ext = hi - lo;
    let mut rng = common::XorShift(0x2545_f491_4f6c_dd1d);
    let mut r = || rng.f();
    let (mut hits, mut ties) = (0, 0);
    for _ in 0..100_000 {
        let o = lo - ext * 0.5 + Vec3::new(r(), r(), r()) * ext * 2.0;
        let target = lo + Vec3::new(r(), r(), r()) * ext;
        let dir = (target - o).normalize();
        let mine = trace(f.top(), &blocks, o, dir);
        let theirs = reference.closest(&mlbvh::trace::Ray::new(o, dir, 0.0, f32::INFINITY));
        assert_eq!(mine.t, theirs.t, "distance differs: ray from {o} along {dir}");
        if mine.tri != theirs.tri {
            ties += 1; // same t, another triangle: a shared edge or vertex
        }
        hits += (mine.t < f32::INFINITY) as u32;
    }
    assert!(hits > 10_000, "only {hits} rays hit");
    assert!(ties < 100, "{ties} id mismatches at equal t");
    eprintln!("{hits} of 100000 rays hit; {ties} ties at equal t");
    std::fs::remove_file(out).ok();
}
