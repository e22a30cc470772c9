//! Generated scenes for tests and benchmarks: any size, no file, no
//! allocation beyond one chunk at a time.
//!
//! [`Soup`] is a deterministic "triangle soup": small random triangles
//! whose centres cluster around a few hundred spheres of varied size inside
//! a unit cube, so its density is uneven like a real scene's.

use super::{CHUNK_TRIANGLES, Chunk, Triangle, TriangleSource};
use crate::error::Result;
use glam::Vec3;

/// A deterministic generated scene of `len` triangles (ids `0..len`).
///
/// ```
/// use mlbvh::TriangleSource;
/// let soup = mlbvh::scene::synthetic::Soup::new(1000, 7);
/// assert_eq!(soup.len(), 1000);
/// ```
#[derive(Clone, Debug)]
pub struct Soup {
    len: u64,
    seed: u64,
}

impl Soup {
    pub fn new(len: u64, seed: u64) -> Self {
        Soup { len: len.min(u32::MAX as u64), seed }
    }

    /// The triangle with id `i`.
    pub fn triangle(&self, i: u64) -> Triangle {
        let mut r = Rng(splitmix(self.seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        // A cluster per id bucket: centre and radius from the cluster's own seed.
        let cluster = i % 509;
        let mut cr = Rng(splitmix(self.seed.wrapping_add(cluster * 7919 + 1)));
        let centre = Vec3::new(cr.f(), cr.f(), cr.f());
        let radius = 0.002 + 0.2 * cr.f() * cr.f();
        let dir = Vec3::new(r.f() - 0.5, r.f() - 0.5, r.f() - 0.5).normalize_or(Vec3::X);
        let p = centre + dir * radius * r.f().cbrt();
        let size = radius * 0.01 + 1e-5;
        let e1 = Vec3::new(r.f() - 0.5, r.f() - 0.5, r.f() - 0.5) * size;
        let e2 = Vec3::new(r.f() - 0.5, r.f() - 0.5, r.f() - 0.5) * size;
        let t = Triangle::new(p, p + e1, p + e2);
        if t.defect().is_some() { Triangle::new(p, p + Vec3::X * size, p + Vec3::Y * size) } else { t }
    }
}

impl TriangleSource for Soup {
    fn len(&self) -> u64 {
        self.len
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        let mut tris = Vec::with_capacity(CHUNK_TRIANGLES.min(self.len as usize));
        let mut ids = Vec::with_capacity(tris.capacity());
        let mut start = 0u64;
        while start < self.len {
            let end = (start + CHUNK_TRIANGLES as u64).min(self.len);
            tris.clear();
            ids.clear();
            for i in start..end {
                tris.push(self.triangle(i));
                ids.push(i as u32);
            }
            f(Chunk { triangles: &tris, ids: &ids })?;
            start = end;
        }
        Ok(())
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct Rng(u64);
impl Rng {
    fn f(&mut self) -> f32 {
        self.0 = splitmix(self.0);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}
