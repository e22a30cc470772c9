//! The wire types: [`Ray`] and [`Hit`] as the ray and hit files (and the
//! GPU buffers) lay them out, and the [`Query`] kinds.

use glam::Vec3;

/// A ray: 32 bytes, `ox oy oz tmin dx dy dz tmax` as f32 (the ray file
/// layout). The direction need not be normalised; t is in its units.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Ray {
    pub origin: [f32; 3],
    pub tmin: f32,
    pub dir: [f32; 3],
    pub tmax: f32,
}
const _: () = assert!(std::mem::size_of::<Ray>() == 32);

impl Ray {
    pub fn new(origin: Vec3, dir: Vec3, tmin: f32, tmax: f32) -> Ray {
        Ray { origin: origin.to_array(), tmin, dir: dir.to_array(), tmax }
    }
    pub fn origin(&self) -> Vec3 {
        Vec3::from_array(self.origin)
    }
    pub fn dir(&self) -> Vec3 {
        Vec3::from_array(self.dir)
    }
    /// A ray that can be traced: finite components, `0 <= tmin <= tmax`
    /// (tmax may be +inf), and a direction that is non-zero once subnormal
    /// components are read as 0 ([`Ray::traced_dir`]) with no component
    /// larger than [`MAX_DIR`] in magnitude. Other rays are misses, counted
    /// as invalid.
    pub fn is_valid(&self) -> bool {
        let d = self.traced_dir();
        self.origin.iter().chain(&self.dir).all(|c| c.is_finite())
            && d != Vec3::ZERO
            && d.abs().max_element() <= MAX_DIR
            && self.tmin >= 0.0
            && self.tmin <= self.tmax
            && !self.tmax.is_nan()
    }

    /// The direction as both backends trace it: subnormal components read
    /// as 0. GPUs may flush subnormals to zero; doing it explicitly keeps
    /// the backends identical, and a component that small moves the ray
    /// less than f32 can resolve anyway (its reciprocal would overflow).
    pub fn traced_dir(&self) -> Vec3 {
        Vec3::from_array(self.dir.map(|c| if c.is_subnormal() { 0.0 } else { c }))
    }
}

/// The largest direction component a valid ray may have, 2^100: up to it
/// the reciprocal direction of the slab test stays a normal f32 with room
/// to spare (it would be subnormal past 2^126). Directions need not be
/// normalised, only within f32's range.
pub const MAX_DIR: f32 = 1_267_650_600_228_229_401_496_703_205_376.0; // 2^100
const _: () = assert!(MAX_DIR.to_bits() == (227 << 23));

/// A hit: 16 bytes, `t` (+inf on a miss), `tri` (original triangle id,
/// `u32::MAX` on a miss), `u`, `v` (barycentrics: the hit point is
/// `(1-u-v)·v0 + u·v1 + v·v2`; 0 on a miss) — the hit file layout.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Hit {
    pub t: f32,
    pub tri: u32,
    pub u: f32,
    pub v: f32,
}
const _: () = assert!(std::mem::size_of::<Hit>() == 16);

impl Hit {
    pub const MISS: Hit = Hit { t: f32::INFINITY, tri: u32::MAX, u: 0.0, v: 0.0 };
    pub fn is_hit(&self) -> bool {
        self.tri != u32::MAX
    }
}

impl Default for Hit {
    fn default() -> Self {
        Hit::MISS
    }
}

/// Closest hit or any hit (occlusion).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Query {
    Closest,
    Any,
}
