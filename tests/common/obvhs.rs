//! obvhs, the outside yardstick: mlbvh triangles converted once, SAH of an
//! obvhs tree in mlbvh's definition, and obvhs's closest hits (one ray,
//! [`Reference::closest`], or many on all cores, [`obvhs_hits`]).

use glam::{Vec3, Vec3A};
use mlbvh::TriangleSource;
use mlbvh::trace::RefHit;
use obvhs::ray::RayHit;
pub use obvhs::triangle::Triangle;

/// An mlbvh triangle as obvhs's.
pub fn triangle(t: &mlbvh::Triangle) -> Triangle {
    vertices(t.v.map(Vec3::from_array))
}

/// A triangle of three vertices as obvhs's.
pub fn vertices(v: [Vec3; 3]) -> Triangle {
    Triangle { v0: Vec3A::from(v[0]), v1: Vec3A::from(v[1]), v2: Vec3A::from(v[2]) }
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

/// An obvhs tree that traverses for the closest hit over its primitive
/// indices: its BVH2 and its CWBVH (obvhs has no trait of its own for it).
pub trait Closest: Sync {
    fn primitive_indices(&self) -> &[u32];
    fn traverse(&self, ray: obvhs::ray::Ray, hit: &mut RayHit, f: impl FnMut(&obvhs::ray::Ray, usize) -> f32);
}

impl Closest for obvhs::bvh2::Bvh2 {
    fn primitive_indices(&self) -> &[u32] {
        &self.primitive_indices
    }
    fn traverse(
        &self,
        ray: obvhs::ray::Ray,
        hit: &mut RayHit,
        f: impl FnMut(&obvhs::ray::Ray, usize) -> f32,
    ) {
        self.ray_traverse(ray, hit, f);
    }
}

impl Closest for obvhs::cwbvh::CwBvh {
    fn primitive_indices(&self) -> &[u32] {
        &self.primitive_indices
    }
    fn traverse(
        &self,
        ray: obvhs::ray::Ray,
        hit: &mut RayHit,
        f: impl FnMut(&obvhs::ray::Ray, usize) -> f32,
    ) {
        self.ray_traverse(ray, hit, f);
    }
}

/// An obvhs tree over a scene's triangles, with their original ids.
pub struct Reference<B> {
    pub bvh: B,
    pub tris: Vec<Triangle>,
    pub ids: Vec<u32>,
}

impl Reference<obvhs::bvh2::Bvh2> {
    /// obvhs's BVH2 over `source`, built with `medium_build()`.
    pub fn medium_bvh2(source: &dyn TriangleSource) -> Self {
        let (tris, ids) = triangles(source);
        Reference { bvh: medium_bvh2(&tris), tris, ids }
    }
}

impl<B: Closest> Reference<B> {
    /// obvhs's closest hit of `r` (its origin, direction and interval as
    /// given), by original triangle id.
    pub fn closest(&self, r: &mlbvh::trace::Ray) -> RefHit {
        let mut hit = RayHit::none();
        let ray = obvhs::ray::Ray::new(Vec3A::from(r.origin()), Vec3A::from(r.dir()), r.tmin, r.tmax);
        let prims = self.bvh.primitive_indices();
        self.bvh.traverse(ray, &mut hit, |ray, i| self.tris[prims[i] as usize].intersect(ray));
        if hit.t < f32::INFINITY {
            RefHit { t: hit.t, tri: self.ids[prims[hit.primitive_id as usize] as usize] }
        } else {
            RefHit::MISS
        }
    }

    /// [`Self::closest`] of every ray, on all cores.
    pub fn closest_all(&self, rays: &[mlbvh::trace::Ray]) -> Vec<RefHit> {
        let per = rays.len().div_ceil(std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
        std::thread::scope(|s| {
            let parts: Vec<_> = rays
                .chunks(per)
                .map(|chunk| s.spawn(move || chunk.iter().map(|r| self.closest(r)).collect::<Vec<_>>()))
                .collect();
            parts.into_iter().flat_map(|p| p.join().unwrap()).collect()
        })
    }
}

/// obvhs's closest hits of `rays` in `scene`, from its BVH2 built with
/// `medium_build()`, on all cores.
pub fn obvhs_hits(scene: &mlbvh::Scene, rays: &[mlbvh::trace::Ray]) -> Vec<RefHit> {
    Reference::medium_bvh2(scene).closest_all(rays)
}
