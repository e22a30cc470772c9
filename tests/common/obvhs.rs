//! obvhs, the outside yardstick: mlbvh triangles converted once, SAH of an
//! obvhs tree in mlbvh's definition, and obvhs's closest hits.

use glam::Vec3A;
use mlbvh::TriangleSource;
pub use obvhs::triangle::Triangle;

/// An mlbvh triangle as obvhs's.
pub fn triangle(t: &mlbvh::Triangle) -> Triangle {
    Triangle { v0: Vec3A::from_array(t.v[0]), v1: Vec3A::from_array(t.v[1]), v2: Vec3A::from_array(t.v[2]) }
}

/// Every triangle of `source` as obvhs's, with its original id.
pub fn triangles(source: &dyn TriangleSource) -> (Vec<Triangle>, Vec<u32>) {
    let (mut tris, mut ids) = (Vec::new(), Vec::new());
    source
        .for_each_chunk(&mut |c| {
            tris.extend(c.triangles.iter().map(triangle));
            ids.extend_from_slice(c.ids);
            Ok(())
        })
        .unwrap();
    (tris, ids)
}

/// obvhs's `medium_build()` BVH2 over `tris`.
pub fn medium_bvh2(tris: &[Triangle]) -> obvhs::bvh2::Bvh2 {
    obvhs::bvh2::builder::build_bvh2_from_tris(
        tris,
        obvhs::BvhBuildParams::medium_build(),
        &mut std::time::Duration::default(),
    )
}

/// SAH of an obvhs BVH2 with mlbvh's definition ([`mlbvh::bvh::sah`];
/// obvhs has none of its own).
pub fn sah(b: &obvhs::bvh2::Bvh2) -> f64 {
    let nodes: Vec<mlbvh::bvh::Node> = b
        .nodes
        .iter()
        .map(|n| mlbvh::bvh::Node {
            min: n.aabb.min.to_array(),
            first: 0,
            max: n.aabb.max.to_array(),
            count: n.prim_count,
        })
        .collect();
    mlbvh::bvh::sah(&nodes)
}
