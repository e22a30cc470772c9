//! The per-block SBVH (CPU twin): valid trees, deterministic bytes, and
//! quality against obvhs on the bundled meshes.

mod common;

use glam::Vec3;
use mlbvh::builder::sbvh::{SbvhOptions, build_cpu};
use mlbvh::bvh::{self, Node};
use mlbvh::{Scene, Triangle, TriangleSource};

fn load(file: &str) -> (Vec<Triangle>, Vec<u32>) {
    let s = Scene::load(common::data(file)).unwrap();
    let (mut t, mut i) = (Vec::new(), Vec::new());
    s.for_each_chunk(&mut |c| {
        t.extend_from_slice(c.triangles);
        i.extend_from_slice(c.ids);
        Ok(())
    })
    .unwrap();
    (t, i)
}

/// SAH of obvhs's `medium_build()` BVH2 over the same triangles, with
/// mlbvh's SAH definition.
fn obvhs_sah(tris: &[Triangle]) -> f64 {
    let o: Vec<_> = tris.iter().map(common::obvhs::triangle).collect();
    common::obvhs::sah(&common::obvhs::medium_bvh2(&o))
}

#[test]
fn sbvh_is_valid_deterministic_and_beats_obvhs_medium() {
    for file in ["good/bunny.obj", "good/dragon_vrip_res4.ply.gz", "good/clearcoat/ClearCoatTest.gltf"] {
        let (tris, ids) = load(file);
        let opt = SbvhOptions::default();
        let a = build_cpu(&tris, &ids, &opt);
        let stats = bvh::validate(&a.nodes, &a.tris, Some(&ids)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(
            stats.references as f64 <= tris.len() as f64 * opt.split_budget as f64 + 1.0,
            "{file}: split budget"
        );
        assert!(stats.max_leaf_size <= opt.max_leaf as usize);
        let b = build_cpu(&tris, &ids, &opt);
        assert!(
            bytemuck::cast_slice::<Node, u8>(&a.nodes) == bytemuck::cast_slice::<Node, u8>(&b.nodes),
            "{file}: nodes differ between runs"
        );
        assert!(a.tris == b.tris, "{file}: triangles differ between runs");
        let theirs = obvhs_sah(&tris);
        assert!(stats.sah <= theirs, "{file}: SAH {} worse than obvhs medium {theirs}", stats.sah);
    }
}

#[test]
fn no_split_budget_means_object_splits_only() {
    let (tris, ids) = load("good/dragon_vrip_res4.ply.gz");
    let t = build_cpu(&tris, &ids, &SbvhOptions { split_budget: 1.0, ..Default::default() });
    let s = bvh::validate(&t.nodes, &t.tris, Some(&ids)).unwrap();
    assert_eq!(s.references, tris.len());
}

fn tri(p: Vec3, s: f32) -> Triangle {
    Triangle::new(p, p + Vec3::X * s, p + Vec3::new(0.0, s, s * 0.5))
}

#[test]
fn pathological_blocks_build_valid_trees() {
    let cases: Vec<Vec<Triangle>> = vec![
        vec![],
        vec![tri(Vec3::ZERO, 1.0)],
        vec![tri(Vec3::ZERO, 1.0), tri(Vec3::ONE, 1.0)],
        vec![tri(Vec3::splat(2.0), 1.0); 1000],
        (0..5000).map(|i| tri(Vec3::new(i as f32, 0.0, 0.0), 0.5)).collect(),
        (0..3000).map(|i| tri(Vec3::new((i % 3) as f32 * 3e37, 1e-30 * i as f32, -2e38), 1e36)).collect(),
        // Long thin triangles across the whole block: spatial splits pay.
        (0..2000)
            .map(|i| {
                Triangle::new(
                    Vec3::new(0.0, i as f32, 0.0),
                    Vec3::new(1000.0, i as f32 + 0.5, 0.0),
                    Vec3::new(500.0, i as f32, 1.0),
                )
            })
            .collect(),
    ];
    for (k, tris) in cases.iter().enumerate() {
        let ids: Vec<u32> = (0..tris.len() as u32).collect();
        let t = build_cpu(tris, &ids, &SbvhOptions::default());
        let s = bvh::validate(&t.nodes, &t.tris, Some(&ids)).unwrap_or_else(|e| panic!("case {k}: {e}"));
        assert!(s.max_leaf_size <= 4, "case {k}");
    }
}

#[test]
fn validate_finds_broken_trees() {
    let (tris, ids) = load("good/dragon_vrip_res4.ply.gz");
    let t = build_cpu(&tris, &ids, &SbvhOptions::default());
    let mut nodes = t.nodes.clone();
    let leaf = nodes.iter().position(|n| n.is_leaf()).unwrap();
    nodes[leaf].max[0] = nodes[leaf].min[0] - 1.0;
    assert!(bvh::validate(&nodes, &t.tris, Some(&ids)).is_err());
    let mut nodes = t.nodes.clone();
    nodes[0].first = 0;
    assert!(bvh::validate(&nodes, &t.tris, Some(&ids)).is_err());
    assert!(bvh::validate(&t.nodes, &t.tris[1..], Some(&ids)).is_err());
    let mut more = ids.clone();
    more.push(u32::MAX);
    assert!(bvh::validate(&t.nodes, &t.tris, Some(&more)).is_err());
}

/// A flat convex 48-gon (a plaza) triangulated as a fan from one rim
/// vertex: `n` long thin triangles that all share that vertex, so every
/// plane across them leaves the apex side with every triangle.
fn fan(n: usize) -> Vec<Triangle> {
    let rim = |k: usize| {
        let a = k as f32 / n as f32 * std::f32::consts::TAU;
        Vec3::new(50.0 * a.cos(), -0.3, 50.0 * a.sin())
    };
    (1..n - 1).map(|k| Triangle::new(rim(0), rim(k), rim(k + 1))).collect()
}

/// Spatial splits reach a fan: a side may keep every reference (its box
/// still ends at the plane), and a block this small still has room for
/// duplicates (`max_refs`' floor of 256 past the triangles). Before both,
/// no split was ever taken there and the tree's SAH was the object-split
/// one.
#[test]
fn a_fan_from_one_vertex_is_split_spatially() {
    let tris = fan(48);
    let ids: Vec<u32> = (0..tris.len() as u32).collect();
    let with = build_cpu(&tris, &ids, &SbvhOptions::default());
    let without = build_cpu(&tris, &ids, &SbvhOptions { split_budget: 1.0, ..Default::default() });
    bvh::validate(&with.nodes, &with.tris, Some(&ids)).unwrap();
    let (a, b) = (bvh::sah(&with.nodes), bvh::sah(&without.nodes));
    assert_eq!(without.tris.len(), tris.len());
    assert!(with.tris.len() > tris.len() + 20, "{} references", with.tris.len());
    assert!(with.tris.len() <= tris.len() + 256);
    assert!(a < 0.8 * b, "SAH {a} with spatial splits, {b} without");
}

/// The WGSL SBVH against its CPU twin: valid, the same tree bit for bit
/// (so SAH equal, well inside 1%), and byte-identical run to run.
#[test]
fn gpu_sbvh_equals_cpu_twin() {
    let Some(ctx) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 512 << 20, ..Default::default() })
    else {
        return;
    };
    let opt = SbvhOptions::default();
    let mut cases: Vec<(String, Vec<Triangle>, Vec<u32>)> =
        ["good/dragon_vrip_res4.ply.gz", "good/clearcoat/ClearCoatTest.gltf"]
            .iter()
            .map(|f| {
                let (t, i) = load(f);
                (f.to_string(), t, i)
            })
            .collect();
    let synthetic: Vec<Vec<Triangle>> = vec![
        vec![tri(Vec3::ZERO, 1.0)],
        vec![tri(Vec3::ZERO, 1.0), tri(Vec3::ONE, 1.0)],
        vec![tri(Vec3::splat(2.0), 1.0); 300],
        (0..2000).map(|i| tri(Vec3::new(i as f32, 0.0, 0.0), 0.5)).collect(),
        (0..2000)
            .map(|i| {
                Triangle::new(
                    Vec3::new(0.0, i as f32, 0.0),
                    Vec3::new(1000.0, i as f32 + 0.5, 0.0),
                    Vec3::new(500.0, i as f32, 1.0),
                )
            })
            .collect(),
        (0..3000).map(|i| tri(Vec3::new((i % 3) as f32 * 3e37, 1e-30 * i as f32, -2e38), 1e36)).collect(),
        fan(48),
    ];
    for (k, t) in synthetic.into_iter().enumerate() {
        let ids = (0..t.len() as u32).collect();
        cases.push((format!("synthetic {k}"), t, ids));
    }
    for (name, tris, ids) in &cases {
        let cpu = build_cpu(tris, ids, &opt);
        let gpu = mlbvh::builder::sbvh::build_gpu(&ctx, tris, ids, &opt).unwrap();
        let s = bvh::validate(&gpu.nodes, &gpu.tris, Some(ids)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let c = bvh::validate(&cpu.nodes, &cpu.tris, Some(ids)).unwrap();
        assert!((s.sah - c.sah).abs() <= 0.01 * c.sah, "{name}: GPU SAH {} vs CPU {}", s.sah, c.sah);
        assert!(gpu == cpu, "{name}: GPU tree differs from the CPU twin");
        let again = mlbvh::builder::sbvh::build_gpu(&ctx, tris, ids, &opt).unwrap();
        assert!(
            bytemuck::cast_slice::<Node, u8>(&again.nodes) == bytemuck::cast_slice::<Node, u8>(&gpu.nodes),
            "{name}: rerun differs"
        );
        assert!(again.tris == gpu.tris);
    }
    assert!(ctx.budget().peak() <= 512 << 20);
}

/// A block of 50,000 triangles: its first levels' tasks are big (a
/// workgroup per chunk of references, bins merged). Deciding the root in
/// one workgroup ran past lavapipe's cap of 65535 loop iterations an
/// invocation, which ends loops early without an error, and the GPU tree
/// differed from the twin.
#[test]
fn gpu_sbvh_equals_cpu_twin_on_a_large_block() {
    let Some(ctx) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: 256 << 20, ..Default::default() })
    else {
        return;
    };
    let (mut tris, mut ids) = load("good/dragon_vrip_res2.ply.gz");
    tris.truncate(50_000);
    ids.truncate(50_000);
    let opt = SbvhOptions::default();
    let cpu = build_cpu(&tris, &ids, &opt);
    let before = ctx.readbacks();
    ctx.budget().reset_peak();
    let gpu = mlbvh::builder::sbvh::build_gpu(&ctx, &tris, &ids, &opt).unwrap();
    let readbacks = ctx.readbacks() - before;
    // What the build charged is what the blocking plans for.
    let planned = mlbvh::builder::sbvh::gpu_bytes(50_000, &opt) + mlbvh::gpu::staging_bytes_for(256 << 20);
    assert!(ctx.budget().peak() <= planned, "peak {} over the planned {planned}", ctx.budget().peak());
    bvh::validate(&gpu.nodes, &gpu.tris, Some(&ids)).unwrap();
    assert!(gpu == cpu, "GPU tree differs from the CPU twin");
    // Levels run back to back on the GPU (indirect dispatches): the loop's
    // state comes back once a submission of 16 levels (the bits of 50,000), then of 8, and the
    // tree once at the end, not a level's totals every level.
    let levels = bvh::depth(&gpu.nodes) as u64 + 1;
    assert!(levels > 16, "{levels} levels: the test needs more than one submission");
    let submissions = 1 + (levels - 16).div_ceil(8);
    assert!(readbacks <= submissions + 2, "{readbacks} read-backs for {levels} levels");
}

/// A block too large for the adapter's bindings is a typed error, not a
/// wgpu validation failure.
#[test]
fn gpu_sbvh_refuses_a_block_beyond_one_binding() {
    let Some(ctx) =
        common::gpu_with(mlbvh::GpuOptions { max_binding_bytes: Some(1 << 20), ..Default::default() })
    else {
        return;
    };
    let (tris, ids) = load("good/dragon_vrip_res4.ply.gz");
    match mlbvh::builder::sbvh::build_gpu(&ctx, &tris, &ids, &SbvhOptions::default()) {
        Err(e @ mlbvh::Error::BlockTooLarge { max_binding, .. }) => {
            assert_eq!(max_binding, ctx.max_binding_bytes());
            assert!(e.to_string().contains("binding"), "{e}")
        }
        other => panic!("expected a block-size error, got {:?}", other.map(|t| t.nodes.len())),
    }
}
